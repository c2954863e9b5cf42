# promtool test rules rules_test.yml: every alert fires on the series it is for, and
# stays quiet on a healthy pod; the recording rules compute what they say.
rule_files: [rules.yml]
evaluation_interval: 1m

tests:
  - name: a healthy pod raises nothing
    interval: 1m
    input_series:
      - series: 'up{job="effloc", instance="a"}'
        values: '1x30'
      - series: 'effloc_ready{job="effloc", instance="a"}'
        values: '1x30'
      - series: 'effloc_requests_total{job="effloc", instance="a", protocol="http", endpoint="/v1/relocalize", status="200"}'
        values: '0+600x30'
      - series: 'effloc_requests_total{job="effloc", instance="a", protocol="http", endpoint="/v1/relocalize", status="503"}'
        values: '0+6x30'
      - series: 'effloc_request_duration_seconds_bucket{job="effloc", instance="a", protocol="http", le="0.05"}'
        values: '0+600x30'
      - series: 'effloc_request_duration_seconds_bucket{job="effloc", instance="a", protocol="http", le="+Inf"}'
        values: '0+600x30'
      - series: 'effloc_admitted_requests{job="effloc", instance="a", scene="lobby"}'
        values: '8x30'
      - series: 'effloc_admission_capacity{job="effloc", instance="a", scene="lobby"}'
        values: '64x30'
      - series: 'effloc_admitted_requests{job="effloc", instance="a", scene="garage"}'
        values: '2x30'
      - series: 'effloc_admission_capacity{job="effloc", instance="a", scene="garage"}'
        values: '64x30'
      - series: 'effloc_model_reload_failed{job="effloc", instance="a", scene="lobby"}'
        values: '0x30'
      - series: 'effloc_inference_failures_total{job="effloc", instance="a", kind="error"}'
        values: '0x30'
      - series: 'effloc_batch_size_sum{job="effloc", instance="a"}'
        values: '0+1200x30'
      - series: 'effloc_batch_size_count{job="effloc", instance="a"}'
        values: '0+400x30'
      # A scene whose poses score as at calibration: 60 frames a minute, median ~0.47.
      - series: 'effloc_confidence_score_bucket{job="effloc", instance="a", scene="lobby", le="0.25"}'
        values: '0+3x30'
      - series: 'effloc_confidence_score_bucket{job="effloc", instance="a", scene="lobby", le="0.45"}'
        values: '0+24x30'
      - series: 'effloc_confidence_score_bucket{job="effloc", instance="a", scene="lobby", le="0.5"}'
        values: '0+42x30'
      - series: 'effloc_confidence_score_bucket{job="effloc", instance="a", scene="lobby", le="+Inf"}'
        values: '0+60x30'
      - series: 'effloc_confidence_score_count{job="effloc", instance="a", scene="lobby"}'
        values: '0+60x30'
      - series: 'effloc_out_of_scene_total{job="effloc", instance="a", scene="lobby", action="answered"}'
        values: '0+3x30'
    alert_rule_test:
      - {eval_time: 20m, alertname: EfflocTargetDown, exp_alerts: []}
      - {eval_time: 20m, alertname: EfflocNotReady, exp_alerts: []}
      - {eval_time: 20m, alertname: EfflocOverloaded, exp_alerts: []}
      - {eval_time: 20m, alertname: EfflocLatencyHigh, exp_alerts: []}
      - {eval_time: 20m, alertname: EfflocQueueNearCapacity, exp_alerts: []}
      - {eval_time: 20m, alertname: EfflocInferenceFailures, exp_alerts: []}
      - {eval_time: 20m, alertname: EfflocModelReloadFailed, exp_alerts: []}
      - {eval_time: 20m, alertname: EfflocSceneDrift, exp_alerts: []}
    promql_expr_test:
      - expr: effloc:out_of_scene:ratio_rate30m
        eval_time: 20m
        exp_samples: [{labels: 'effloc:out_of_scene:ratio_rate30m{job="effloc", scene="lobby"}', value: 0.05}]
      - expr: effloc:batch_size:mean5m
        eval_time: 20m
        exp_samples: [{labels: 'effloc:batch_size:mean5m{job="effloc"}', value: 3}]
      - expr: effloc:requests_overloaded:ratio_rate5m
        eval_time: 20m
        exp_samples: [{labels: 'effloc:requests_overloaded:ratio_rate5m{job="effloc"}', value: 0.009900990099009901}]
      - expr: effloc:admission:ratio
        eval_time: 20m
        exp_samples: [{labels: 'effloc:admission:ratio{job="effloc"}', value: 0.125}]
      - expr: effloc:requests:rate5m{status="200"}
        eval_time: 20m
        exp_samples: [{labels: 'effloc:requests:rate5m{job="effloc", protocol="http", status="200"}', value: 10}]

  - name: a pod that cannot be scraped
    interval: 1m
    input_series:
      - series: 'up{job="effloc", instance="a"}'
        values: '1 1 0 0 0 0'
    alert_rule_test:
      - eval_time: 5m
        alertname: EfflocTargetDown
        exp_alerts:
          - exp_labels: {severity: critical, job: effloc, instance: a}
            exp_annotations:
              summary: "effloc a cannot be scraped"
              description: "Prometheus has not reached a for a minute: the pod is gone or hung."

  - name: a pod that never warms up
    interval: 1m
    input_series:
      - series: 'effloc_ready{job="effloc", instance="a"}'
        values: '0x5'
    alert_rule_test:
      - {eval_time: 1m, alertname: EfflocNotReady, exp_alerts: []}
      - eval_time: 3m
        alertname: EfflocNotReady
        exp_alerts:
          - exp_labels: {severity: warning, job: effloc, instance: a}
            exp_annotations:
              summary: "effloc a is not ready"
              description: "The model has not loaded and warmed up for 2 minutes (start-up takes ~2 s); /readyz answers 503."

  - name: a full service refusing a tenth of its requests
    interval: 1m
    input_series:
      - series: 'effloc_requests_total{job="effloc", instance="a", protocol="http", endpoint="/v1/scenes/{scene}/relocalize", scene="lobby", status="200"}'
        values: '0+540x20'
      - series: 'effloc_requests_total{job="effloc", instance="a", protocol="grpc", endpoint="Relocalize", scene="lobby", status="UNAVAILABLE"}'
        values: '0+60x20'
      # One scene full, one idle: the alert is about the fullest.
      - series: 'effloc_admitted_requests{job="effloc", instance="a", scene="lobby"}'
        values: '60x20'
      - series: 'effloc_admission_capacity{job="effloc", instance="a", scene="lobby"}'
        values: '64x20'
      - series: 'effloc_admitted_requests{job="effloc", instance="a", scene="garage"}'
        values: '0x20'
      - series: 'effloc_admission_capacity{job="effloc", instance="a", scene="garage"}'
        values: '64x20'
    alert_rule_test:
      - eval_time: 12m
        alertname: EfflocOverloaded
        exp_alerts:
          - exp_labels: {severity: warning, job: effloc}
            exp_annotations:
              summary: "effloc effloc refuses 10% of relocalizations with 503"
              description: "More than 5% of requests found the service full for 5 minutes: add replicas (the HPA's maximum may be reached)."
      - eval_time: 12m
        alertname: EfflocQueueNearCapacity
        exp_alerts:
          - exp_labels: {severity: warning, job: effloc}
            exp_annotations:
              summary: "effloc effloc holds 93.75% of the requests it admits"
              description: "A scene's admitted requests have been above 80% of --queue-capacity for a minute: its next burst is answered 503."

  - name: a slow service
    interval: 1m
    input_series:
      - series: 'effloc_request_duration_seconds_bucket{job="effloc", instance="a", protocol="http", le="0.5"}'
        values: '0+10x30'
      - series: 'effloc_request_duration_seconds_bucket{job="effloc", instance="a", protocol="http", le="1"}'
        values: '0+100x30'
      - series: 'effloc_request_duration_seconds_bucket{job="effloc", instance="a", protocol="http", le="+Inf"}'
        values: '0+100x30'
    alert_rule_test:
      - {eval_time: 10m, alertname: EfflocLatencyHigh, exp_alerts: []}
      - eval_time: 20m
        alertname: EfflocLatencyHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: effloc}
            exp_annotations:
              summary: "effloc effloc p99 latency is 994.4ms"
              description: "The 99th percentile of relocalization time has been above 500 ms for 10 minutes (measured on 2 cores: ~25 ms for a lone request, ~220 ms with 16 concurrent clients per pod, BENCHMARKS.md)."

  - name: inference failing
    interval: 1m
    input_series:
      - series: 'effloc_inference_failures_total{job="effloc", instance="a", kind="error"}'
        values: '0 0 0 2 5 5'
    alert_rule_test:
      - {eval_time: 2m, alertname: EfflocInferenceFailures, exp_alerts: []}
      - eval_time: 5m
        alertname: EfflocInferenceFailures
        exp_alerts:
          - exp_labels: {severity: critical, job: effloc, instance: a}
            exp_annotations:
              summary: "effloc a: 5 inference batches failed in 5 minutes"
              description: "ONNX Runtime failed or panicked on a batch; its requests were answered 500. See the pod's log (\"inference failed\")."

  - name: a model file that fails to load
    interval: 1m
    input_series:
      - series: 'effloc_model_reload_failed{job="effloc", instance="a", scene="lobby"}'
        values: '0 0 1 1 1 1'
      - series: 'effloc_model_reload_failed{job="effloc", instance="a", scene="garage"}'
        values: '0x5'
    alert_rule_test:
      - {eval_time: 2m, alertname: EfflocModelReloadFailed, exp_alerts: []}
      - eval_time: 4m
        alertname: EfflocModelReloadFailed
        exp_alerts:
          - exp_labels: {severity: warning, job: effloc, instance: a, scene: lobby}
            exp_annotations:
              summary: "effloc a: the newest model file of scene lobby failed to load"
              description: "The previous version (if any) keeps serving. GET /v1/models shows the reason in the scene's `error`; the log says \"model reload failed\"."

  - name: no request ever refused
    interval: 1m
    input_series:
      - series: 'effloc_requests_total{job="effloc", instance="a", protocol="http", endpoint="/v1/relocalize", status="200"}'
        values: '0+600x10'
    promql_expr_test:
      - expr: effloc:requests_overloaded:ratio_rate5m
        eval_time: 8m
        exp_samples: [{labels: 'effloc:requests_overloaded:ratio_rate5m{job="effloc"}', value: 0}]

  - name: a scene whose frames stopped looking like it (drift)
    interval: 1m
    input_series:
      # 40 frames a minute that scored as at calibration for an hour, then the
      # lights changed: from minute 60 nearly every frame scores under 0.25.
      - series: 'effloc_confidence_score_bucket{job="effloc", instance="a", scene="garage", le="0.25"}'
        values: '0+1x59 60+38x120'
      - series: 'effloc_confidence_score_bucket{job="effloc", instance="a", scene="garage", le="0.5"}'
        values: '0+30x59 1770+39x120'
      - series: 'effloc_confidence_score_bucket{job="effloc", instance="a", scene="garage", le="+Inf"}'
        values: '0+40x59 2360+40x120'
      - series: 'effloc_confidence_score_count{job="effloc", instance="a", scene="garage"}'
        values: '0+40x59 2360+40x120'
    alert_rule_test:
      - {eval_time: 59m, alertname: EfflocSceneDrift, exp_alerts: []}
      # The 30-minute median falls below 0.25 about 20 minutes after the change,
      # and the alert waits 30 more.
      - {eval_time: 85m, alertname: EfflocSceneDrift, exp_alerts: []}
      - eval_time: 130m
        alertname: EfflocSceneDrift
        exp_alerts:
          - exp_labels: {severity: warning, job: effloc, scene: garage}
            exp_annotations:
              summary: "effloc effloc: scene garage's median confidence is 0.13"
              description: "For 30 minutes the median confidence of scene garage has been under 0.25, half what its held-out frames scored at export (~0.45-0.5): its light changed, furniture moved, a camera broke or points elsewhere. Look at effloc:out_of_scene:ratio_rate30m, and re-record and retrain the scene if it has changed."
