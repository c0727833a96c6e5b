# gRPC streams are long-lived HTTP/2 connections: a ClusterIP Service balances connections, not
# streams. Two ways in:
# - strm-grpc (headless): DNS returns every ready pod; clients use "dns:///strm-grpc.strm:50051" with
#   the round_robin policy, or a mesh / gateway balances per request (appProtocol: grpc tells it).
# - strm: a stable virtual IP for REST and for gRPC clients behind an L7 proxy (Envoy, an Ingress).
apiVersion: v1
kind: Service
metadata:
  name: strm-grpc
  labels: {app.kubernetes.io/name: strm}
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector: {app.kubernetes.io/name: strm, app.kubernetes.io/component: localizer}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
---
apiVersion: v1
kind: Service
metadata:
  name: strm
  labels: {app.kubernetes.io/name: strm}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: strm, app.kubernetes.io/component: localizer}
  ports:
    - {name: rest, port: 8080, targetPort: rest, appProtocol: http}
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
