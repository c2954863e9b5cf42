# The HTTP API behind ingress-nginx, each scene kept on one pod by consistent hashing
# of the request URI (/v1/scenes/{scene}/relocalize names the scene): every pod can
# serve every scene (the model folder is a shared read-only volume, pvc.yaml), but
# each loads only the scenes hashed to it (EFFLOC_PRELOAD=none in deployment.yaml),
# so N pods hold about 1/N of the scenes each, and a pod that joins or leaves moves
# only about 1/N of them. ingress-nginx's `upstream-hash-by` balances with a
# consistent-hash ring over the pods' endpoints (its Lua chash balancer); the same
# scheme with plain nginx (`hash $request_uri consistent`) is deploy/nginx/ and is
# tested there with three processes (deploy/tests/test_sharding.py).
#
# Why ingress-nginx: the controller the NetworkPolicy already admits, and the most
# widely deployed one; Envoy's ring_hash (a Gateway's BackendTrafficPolicy, or a
# route's hash_policy on :path) is the equivalent elsewhere.
# gRPC carries the scene in the message, not the path, so gRPC clients send the scene
# in the `x-effloc-scene` metadata too, and the second Ingress below hashes on it
# (effloc refuses a call whose metadata and message name different scenes).
# Sizing pods and replicas: docs/scenes.md.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
  annotations:
    nginx.ingress.kubernetes.io/upstream-hash-by: "$request_uri"
    # effloc answers larger frames with its own JSON 413 (EFFLOC_MAX_BODY_BYTES: 4 MiB).
    nginx.ingress.kubernetes.io/proxy-body-size: "8m"
    # A cold scene's first request waits for its load (up to the request timeout).
    nginx.ingress.kubernetes.io/proxy-read-timeout: "30"
spec:
  ingressClassName: nginx
  rules:
    - http:
        paths:
          - path: /v1/
            pathType: Prefix
            backend:
              service:
                name: effloc
                port: {name: http}
---
# gRPC, each scene on one pod by its `x-effloc-scene` metadata. ingress-nginx speaks
# HTTP/2 to clients only over TLS (ALPN), so this Ingress needs a host and a
# certificate: replace `effloc-grpc.example.com` and create the `effloc-grpc-tls`
# Secret (kubectl create secret tls effloc-grpc-tls --cert ... --key ...), or let
# cert-manager issue it. To the pods it speaks cleartext HTTP/2 (backend-protocol
# GRPC) on the Service's grpc port. HTTP and gRPC are two rings (their ports differ),
# so a scene used over both protocols may be resident on two pods.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: effloc-grpc
  labels: {app.kubernetes.io/name: effloc}
  annotations:
    nginx.ingress.kubernetes.io/backend-protocol: "GRPC"
    nginx.ingress.kubernetes.io/upstream-hash-by: "$http_x_effloc_scene"
    # A stream's body is all of its frames; effloc bounds each message and the gap
    # between two (EFFLOC_MAX_BODY_BYTES, EFFLOC_REQUEST_TIMEOUT_MS).
    nginx.ingress.kubernetes.io/proxy-body-size: "0"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "30"
spec:
  ingressClassName: nginx
  tls:
    - hosts: [effloc-grpc.example.com]
      secretName: effloc-grpc-tls
  rules:
    - host: effloc-grpc.example.com
      http:
        paths:
          - path: /effloc.v1.Relocalizer/
            pathType: Prefix
            backend:
              service:
                name: effloc
                port: {name: grpc}
