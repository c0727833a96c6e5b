# API keys, configured by their sha256 only (python -m service.auth new prints a key and its hash).
# Replace the placeholder digests, or create the Secret out of band:
#   kubectl -n strm create secret generic strm-api-keys --from-literal=STRM_API_KEYS='[...]'
apiVersion: v1
kind: Secret
metadata:
  name: strm-api-keys
  labels: {app.kubernetes.io/name: strm}
type: Opaque
stringData:
  STRM_API_KEYS: >-
    [{"name": "fleet", "sha256": "0000000000000000000000000000000000000000000000000000000000000000", "scopes": ["localize"]},
     {"name": "ops", "sha256": "1111111111111111111111111111111111111111111111111111111111111111", "scopes": ["admin"]}]
