apiVersion: apps/v1
kind: Deployment
metadata:
  name: strm
  labels: {app.kubernetes.io/name: strm, app.kubernetes.io/component: localizer}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: strm, app.kubernetes.io/component: localizer}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: strm, app.kubernetes.io/component: localizer}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Longer than STRM_SHUTDOWN_GRACE_S: SIGTERM drains (streams end with UNAVAILABLE "resume with
      # session_id=..." after their in-flight frames are saved), then the listeners stop.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: strm
          image: strm:latest
          args: ["serve"]
          ports:
            - {name: rest, containerPort: 8080, protocol: TCP}
            - {name: grpc, containerPort: 50051, protocol: TCP}
          envFrom:
            - configMapRef: {name: strm-config}
            - secretRef: {name: strm-api-keys}
          env:
            - name: OMP_NUM_THREADS
              value: "1"
          startupProbe:
            httpGet: {path: /healthz, port: rest}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            # 503 while the registry loads, while warming models and while draining
            httpGet: {path: /readyz, port: rest}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: rest}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: registry, mountPath: /var/lib/strm/registry}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: registry
          persistentVolumeClaim: {claimName: strm-registry}
        - name: tmp
          emptyDir: {sizeLimit: 2Gi}
