# The bearer tokens effloc requires (the API's and the admin routes'), mounted read-only
# at /run/secrets/effloc. Replace both before applying, e.g.
#   kubectl create secret generic effloc-tokens --dry-run=client -o yaml \
#     --from-literal=api-token="$(openssl rand -hex 32)" \
#     --from-literal=admin-token="$(openssl rand -hex 32)" > secret.yaml
# The placeholders below contain spaces on purpose: effloc refuses them at start-up
# ("the token contains whitespace"), so a deployment never runs on a known token.
apiVersion: v1
kind: Secret
metadata:
  name: effloc-tokens
  labels: {app.kubernetes.io/name: effloc}
type: Opaque
stringData:
  api-token: "replace me: openssl rand -hex 32"
  admin-token: "replace me: openssl rand -hex 32"
