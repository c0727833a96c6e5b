# KubeRay: a RayCluster for `strm tune` (the KubeRay operator installed: helm install kuberay-operator
# kuberay/kuberay-operator). Image: deploy/Dockerfile --target tune, pushed where the cluster pulls from.
#   kubectl apply -f deploy/ray/raycluster.yaml
#   kubectl cp DATASET.h5 and drives/ into the strm-tune-data volume (mounted at /data), then
#   kubectl exec -it $(kubectl get pod -l ray.io/cluster=strm-tune,ray.io/node-type=head -o name) -- \
#       strm tune /data/train64.h5 --val-drives /data/drives/drive_006 --address auto --out /data/tune
# The volume is ReadWriteMany, so every node sees TUNE_DIR: trials checkpoint there and `--resume` works.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: strm-tune-data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: strm-tune
  labels:
    app.kubernetes.io/name: strm-tune
spec:
  rayVersion: "2.61.0"
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "2"
    template:
      spec:
        securityContext:
          runAsUser: 10001
          runAsGroup: 10001
          fsGroup: 10001
        containers:
          - name: ray-head
            image: strm-tune:latest
            env:
              - name: OMP_NUM_THREADS
                value: "1"
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              requests: {cpu: "2", memory: 8Gi}
              limits: {cpu: "2", memory: 8Gi}
            volumeMounts:
              - {name: data, mountPath: /data}
              - {name: shm, mountPath: /dev/shm}
        volumes:
          - name: data
            persistentVolumeClaim: {claimName: strm-tune-data}
          - name: shm
            emptyDir: {medium: Memory, sizeLimit: 2Gi}
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
      minReplicas: 1
      maxReplicas: 8
      rayStartParams: {}
      template:
        spec:
          securityContext:
            runAsUser: 10001
            runAsGroup: 10001
            fsGroup: 10001
          containers:
            - name: ray-worker
              image: strm-tune:latest
              env:
                - name: OMP_NUM_THREADS
                  value: "1"
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: data, mountPath: /data}
                - {name: shm, mountPath: /dev/shm}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: strm-tune-data}
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 4Gi}
