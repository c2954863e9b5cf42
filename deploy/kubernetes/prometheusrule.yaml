# Generated from deploy/prometheus/rules.yml by deploy/prometheus/to-prometheusrule.py:
# edit rules.yml, then rerun it.
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
spec:
  groups:
    - name: effloc.recording
      rules:
        # Answers per second by status code (HTTP codes; gRPC codes by name), over
        # every relocalization route (/v1/relocalize, /relocalize, /v1/scenes/{scene}/relocalize).
        - record: effloc:requests:rate5m
          expr: sum by (job, protocol, status) (rate(effloc_requests_total{endpoint=~".*/relocalize|Relocalize|RelocalizeStream"}[5m]))
        # The fraction of relocalizations refused because the service was full (0, not
        # nothing, while no 503 has ever been answered).
        - record: effloc:requests_overloaded:ratio_rate5m
          expr: |
            (
              sum by (job) (rate(effloc_requests_total{endpoint=~".*/relocalize|Relocalize|RelocalizeStream", status=~"503|UNAVAILABLE"}[5m]))
              or
              0 * sum by (job) (rate(effloc_requests_total{endpoint=~".*/relocalize|Relocalize|RelocalizeStream"}[5m]))
            )
              /
            sum by (job) (rate(effloc_requests_total{endpoint=~".*/relocalize|Relocalize|RelocalizeStream"}[5m]))
        - record: effloc:request_duration_seconds:p50_5m
          expr: histogram_quantile(0.50, sum by (job, le) (rate(effloc_request_duration_seconds_bucket[5m])))
        - record: effloc:request_duration_seconds:p99_5m
          expr: histogram_quantile(0.99, sum by (job, le) (rate(effloc_request_duration_seconds_bucket[5m])))
        # Where the time goes, per stage of the data path.
        - record: effloc:stage_duration_seconds:p99_5m
          expr: |
            label_replace(histogram_quantile(0.99, sum by (job, le) (rate(effloc_decode_duration_seconds_bucket[5m]))), "stage", "decode", "", "")
            or label_replace(histogram_quantile(0.99, sum by (job, le) (rate(effloc_preprocess_duration_seconds_bucket[5m]))), "stage", "preprocess", "", "")
            or label_replace(histogram_quantile(0.99, sum by (job, le) (rate(effloc_queue_duration_seconds_bucket[5m]))), "stage", "queue", "", "")
            or label_replace(histogram_quantile(0.99, sum by (job, le) (rate(effloc_inference_duration_seconds_bucket[5m]))), "stage", "inference", "", "")
        - record: effloc:batch_size:mean5m
          expr: sum by (job) (rate(effloc_batch_size_sum[5m])) / sum by (job) (rate(effloc_batch_size_count[5m]))
        # Each scene admits up to its own capacity: the fullest scene's share.
        - record: effloc:admission:ratio
          expr: max by (job) (effloc_admitted_requests / effloc_admission_capacity)
        # How far each scene's poses can be trusted (scenes whose model has a scene
        # index): the median confidence score, and the share of frames judged not of
        # the scene. The score is calibrated per scene: ~0.45-0.5 on held-out frames.
        - record: effloc:confidence_score:p50_30m
          expr: histogram_quantile(0.50, sum by (job, scene, le) (rate(effloc_confidence_score_bucket[30m])))
        - record: effloc:out_of_scene:ratio_rate30m
          expr: |
            sum by (job, scene) (rate(effloc_out_of_scene_total[30m]))
              /
            sum by (job, scene) (rate(effloc_confidence_score_count[30m]))

    - name: effloc.alerts
      rules:
        - alert: EfflocTargetDown
          expr: up{job="effloc"} == 0
          for: 1m
          labels: {severity: critical}
          annotations:
            summary: "effloc {{ $labels.instance }} cannot be scraped"
            description: "Prometheus has not reached {{ $labels.instance }} for a minute: the pod is gone or hung."
        - alert: EfflocNotReady
          expr: effloc_ready == 0
          for: 2m
          labels: {severity: warning}
          annotations:
            summary: "effloc {{ $labels.instance }} is not ready"
            description: "The model has not loaded and warmed up for 2 minutes (start-up takes ~2 s); /readyz answers 503."
        - alert: EfflocOverloaded
          expr: effloc:requests_overloaded:ratio_rate5m > 0.05
          for: 5m
          labels: {severity: warning}
          annotations:
            summary: "effloc {{ $labels.job }} refuses {{ $value | humanizePercentage }} of relocalizations with 503"
            description: "More than 5% of requests found the service full for 5 minutes: add replicas (the HPA's maximum may be reached)."
        - alert: EfflocLatencyHigh
          expr: effloc:request_duration_seconds:p99_5m > 0.5
          for: 10m
          labels: {severity: warning}
          annotations:
            summary: "effloc {{ $labels.job }} p99 latency is {{ $value | humanizeDuration }}"
            description: "The 99th percentile of relocalization time has been above 500 ms for 10 minutes (measured on 2 cores: ~25 ms for a lone request, ~220 ms with 16 concurrent clients per pod, BENCHMARKS.md)."
        - alert: EfflocQueueNearCapacity
          expr: effloc:admission:ratio > 0.8
          for: 1m
          labels: {severity: warning}
          annotations:
            summary: "effloc {{ $labels.job }} holds {{ $value | humanizePercentage }} of the requests it admits"
            description: "A scene's admitted requests have been above 80% of --queue-capacity for a minute: its next burst is answered 503."
        - alert: EfflocInferenceFailures
          expr: sum by (job, instance) (increase(effloc_inference_failures_total[5m])) > 0
          labels: {severity: critical}
          annotations:
            summary: "effloc {{ $labels.instance }}: {{ $value }} inference batches failed in 5 minutes"
            description: "ONNX Runtime failed or panicked on a batch; its requests were answered 500. See the pod's log (\"inference failed\")."
        - alert: EfflocModelReloadFailed
          expr: max by (job, instance, scene) (effloc_model_reload_failed) > 0
          for: 1m
          labels: {severity: warning}
          annotations:
            summary: "effloc {{ $labels.instance }}: the newest model file of scene {{ $labels.scene }} failed to load"
            description: "The previous version (if any) keeps serving. GET /v1/models shows the reason in the scene's `error`; the log says \"model reload failed\"."
        - alert: EfflocSceneDrift
          expr: |
            effloc:confidence_score:p50_30m < 0.25
              and on (job, scene)
            sum by (job, scene) (rate(effloc_confidence_score_count[30m])) > 0.05
          for: 30m
          labels: {severity: warning}
          annotations:
            summary: "effloc {{ $labels.job }}: scene {{ $labels.scene }}'s median confidence is {{ $value | printf \"%.2f\" }}"
            description: "For 30 minutes the median confidence of scene {{ $labels.scene }} has been under 0.25, half what its held-out frames scored at export (~0.45-0.5): its light changed, furniture moved, a camera broke or points elsewhere. Look at effloc:out_of_scene:ratio_rate30m, and re-record and retrain the scene if it has changed."
