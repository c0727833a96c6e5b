# The content-addressed bundle store, shared by every replica (ReadWriteMany: NFS, CephFS, EFS, Filestore...).
# The catalog is in Redis (STRM_REGISTRY_CATALOG=redis), whose pub/sub tells every replica about uploads.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: strm-registry
  labels: {app.kubernetes.io/name: strm}
spec:
  accessModes: [ReadWriteMany]
  resources: {requests: {storage: 20Gi}}
