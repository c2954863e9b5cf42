# Who may reach an effloc pod: the ingress controller's pods (HTTP and gRPC; not the
# rest of its namespace: admission webhooks and whatever else runs there), Prometheus
# (the admin port: /metrics), nothing else. Both selectors of a `from` entry must
# match (namespace AND pod). The kubelet's probes come from the node itself,
# which network plugins (Calico, Cilium, the cloud CNIs) admit whatever the policy;
# where yours does not, add the nodes' CIDR as an ipBlock to the probes' port.
# Adjust the namespace names to your cluster's (these are the charts' defaults).
# No egress is needed: models come from the volume, tokens from the Secret.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: effloc}
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - namespaceSelector:
            matchLabels: {kubernetes.io/metadata.name: ingress-nginx}
          podSelector:
            matchLabels:
              app.kubernetes.io/name: ingress-nginx
              app.kubernetes.io/component: controller
      ports:
        - {port: http, protocol: TCP}
        - {port: grpc, protocol: TCP}
    - from:
        - namespaceSelector:
            matchLabels: {kubernetes.io/metadata.name: monitoring}
          podSelector:
            matchLabels: {app.kubernetes.io/name: prometheus}
      ports:
        - {port: admin, protocol: TCP}
  egress: []
