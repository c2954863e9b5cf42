# effloc on Kubernetes: one pod serves one model on 2 cores. Sizes come from
# measurements on a 2-core box (BENCHMARKS.md, deploy/README.md): ready 1.6-1.9 s after
# start, RSS 275 MiB idle and 360-425 MiB under load with 1280x960 JPEGs (measured when a
# scene's sessions each held their own weights; a scene now costs less, below).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc, app.kubernetes.io/component: relocalizer}
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels: {app.kubernetes.io/name: effloc}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: effloc, app.kubernetes.io/component: relocalizer}
    spec:
      # Above the preStop delay (5 s) plus --request-timeout-ms (10 s): every admitted
      # request is answered before the kubelet kills the container.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's `effloc` user
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: effloc
          image: effloc:0.1.0  # build with the Dockerfile, push, and rename here or with kustomize `images:`
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          env:
            # The model repository: every *.onnx on the volume is a scene; a file the
            # training pipeline adds or replaces is loaded and swapped in while serving.
            - {name: EFFLOC_MODELS, value: /models}
            - {name: EFFLOC_ADDR, value: "0.0.0.0:8080"}
            - {name: EFFLOC_GRPC_ADDR, value: "0.0.0.0:50051"}
            # /metrics and the reload route on a port of their own, which the
            # NetworkPolicy opens to Prometheus only; the probes answer on both.
            - {name: EFFLOC_ADMIN_ADDR, value: "0.0.0.0:9090"}
            # Bearer tokens from the effloc-tokens Secret (secret.yaml): the API needs
            # one, and so do the admin routes. A token that is short or still the
            # placeholder stops start-up with a line saying so.
            - {name: EFFLOC_API_TOKEN_FILE, value: /run/secrets/effloc/api-token}
            - {name: EFFLOC_ADMIN_TOKEN_FILE, value: /run/secrets/effloc/admin-token}
            - {name: EFFLOC_LOG_FORMAT, value: json}
            - {name: EFFLOC_REQUEST_TIMEOUT_MS, value: "10000"}
            # 64 admitted requests x 4 MiB bodies stay far below the memory limit; a
            # 1280x960 JPEG is ~0.4 MiB. Whatever they are, the bytes admitted requests
            # hold are bounded by EFFLOC_MAX_INFLIGHT_BYTES, by default a quarter of the
            # container's limit (256 MiB of 1 Gi): beyond it, 503 + Retry-After.
            - {name: EFFLOC_MAX_BODY_BYTES, value: "4194304"}
            # Every upload comes from the ingress controller's address: the per-client
            # bound belongs there (ingress-nginx buffers request bodies, so slow uploads
            # never reach the pod; limit-connections bounds each client), not here.
            - {name: EFFLOC_MAX_UPLOADS_PER_PEER, value: "0"}
            - {name: EFFLOC_MAX_UPLOAD_BYTES_PER_PEER, value: "0"}
            - {name: EFFLOC_QUEUE_CAPACITY, value: "64"}
            # Scenes load on their first request (the ingress hashes each scene to one
            # pod: ingress.yaml) and the least recently used go when the resident cap,
            # half the 1 GiB limit by default (5 full-EffLoc fp32 scenes), needs room.
            - {name: EFFLOC_PRELOAD, value: "none"}
            # Each version's optimised model is kept in /tmp (the emptyDir below), so a
            # scene evicted and requested again, or loaded again after a container
            # restart, loads in ~0.8 s instead of ~1.7: room for the 5 scenes the cap
            # holds, and the emptyDir keeps space for loads in flight.
            - {name: EFFLOC_OPTIMIZED_CACHE_BYTES, value: "268435456"}
          ports:
            - {name: http, containerPort: 8080, protocol: TCP}
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: admin, containerPort: 9090, protocol: TCP}
          # Start-up: model load + warm-up took 1.6-1.9 s to /readyz on 2 cores; allow
          # 30 s (slow volumes, busy nodes) before liveness takes over.
          # The probes go to the admin listener: its connection places are its own, so
          # clients that fill the public listener's (--max-connections) cannot fail a
          # probe and make the kubelet restart or unlist a pod that serves.
          startupProbe:
            httpGet: {path: /readyz, port: admin}
            periodSeconds: 1
            failureThreshold: 30
          livenessProbe:
            httpGet: {path: /livez, port: admin}
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: admin}
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 2
          lifecycle:
            # Endpoints are removed asynchronously: keep serving for 5 s after the pod
            # is marked terminating, then SIGTERM stops new work and drains the rest.
            preStop:
              sleep: {seconds: 5}
          resources:
            requests: {cpu: "2", memory: 512Mi}
            # No CPU limit: 2 inference threads + preprocessing are sized for the 2
            # requested cores, and CFS throttling would show up as tail latency.
            # Memory is per resident scene: 72 MiB for full EffLoc fp32 (the resident
            # cap counts 88), 45 for its INT8 export, 25 for the compact INT8 one
            # (BENCHMARKS.md "What a scene costs"); a first load holds ~1.6 x that
            # until it settles. docs/scenes.md ("Sizing") turns this into scenes per pod.
            limits: {memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: tmp, mountPath: /tmp}
            - {name: tokens, mountPath: /run/secrets/effloc, readOnly: true}
      volumes:
        # Owner-read only; the kubelet adds group read for the pod's fsGroup (10001),
        # so the effloc user, and no one else in the container, can read them.
        - name: tokens
          secret: {secretName: effloc-tokens, defaultMode: 0400}
        # The scene models, e.g. a ReadOnlyMany volume the training pipeline writes
        # one <scene>.onnx per scene to (write aside, then rename: hidden files are
        # skipped). Drop this volume (and its mount) to serve the model baked into
        # the image instead.
        - name: models
          persistentVolumeClaim: {claimName: effloc-models, readOnly: true}
        - name: tmp
          # The optimised-model cache (EFFLOC_OPTIMIZED_CACHE_BYTES, 256 MiB) and each
          # load in flight's optimised model (about the size of its file) as it is
          # written: room for several at a time.
          emptyDir: {sizeLimit: 512Mi}
