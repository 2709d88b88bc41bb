# A standing Ray cluster for trackref3d on KubeRay (ray.io/v1; KubeRay 1.2 or newer).
#
#   kubectl apply -f deploy/kuberay/models-pvc.yaml      # once: the model weights' volume
#   kubectl create secret generic trackref3d-s3 ...      # once: see secret.example.yaml
#   kubectl apply -f deploy/kuberay/raycluster.yaml
#   kubectl port-forward svc/trackref3d-head-svc 8265:8265
#   ray job submit --address http://127.0.0.1:8265 -- python /app/jobs/label_scenes.py ...
#
# Groups:
#   head         runs the job drivers and the GCS; num-cpus 0 keeps tasks and actors off it
#   cpu-workers  CPU pods: tracking, consensus, field training (train_fields.py), CPU-only backends
#   gpu-workers  one GPU per pod: the perception pools of label_scenes.py (--gpus-per-worker)
# The in-tree autoscaler adds pods of a group when Ray has pending tasks or actors that fit it,
# between minReplicas and maxReplicas, and removes pods idle for idleTimeoutSeconds.
# deploy/README.md explains how to size the groups for a job.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: trackref3d
  labels:
    app.kubernetes.io/name: trackref3d
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
    resources:
      requests: {cpu: 500m, memory: 512Mi}
      limits: {cpu: 500m, memory: 512Mi}
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"
    template:
      metadata:
        labels:
          app.kubernetes.io/name: trackref3d
          app.kubernetes.io/component: ray-head
      spec:
        containers:
          - name: ray-head
            image: ghcr.io/trackref3d/trackref3d:0.1.0
            ports:
              - {name: gcs-server, containerPort: 6379}
              - {name: dashboard, containerPort: 8265}
              - {name: client, containerPort: 10001}
              - {name: metrics, containerPort: 8080}
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
            env: &s3-env
              - name: AWS_ACCESS_KEY_ID
                valueFrom:
                  secretKeyRef: {name: trackref3d-s3, key: access-key-id}
              - name: AWS_SECRET_ACCESS_KEY
                valueFrom:
                  secretKeyRef: {name: trackref3d-s3, key: secret-access-key}
              - name: TRACKREF3D_S3_ENDPOINT_URL
                valueFrom:
                  secretKeyRef: {name: trackref3d-s3, key: endpoint-url, optional: true}
              - name: AWS_DEFAULT_REGION
                valueFrom:
                  secretKeyRef: {name: trackref3d-s3, key: region, optional: true}
            volumeMounts: &mounts
              - {name: models, mountPath: /models, readOnly: true}
              - {name: shm, mountPath: /dev/shm}
        volumes:
          - name: models
            persistentVolumeClaim: {claimName: trackref3d-models, readOnly: true}
          - name: shm
            emptyDir: {medium: Memory, sizeLimit: 4Gi}
  workerGroupSpecs:
    - groupName: cpu-workers
      replicas: 1
      minReplicas: 0
      maxReplicas: 16
      rayStartParams: {}
      template:
        metadata:
          labels:
            app.kubernetes.io/name: trackref3d
            app.kubernetes.io/component: ray-cpu-worker
        spec:
          containers:
            - name: ray-worker
              image: ghcr.io/trackref3d/trackref3d:0.1.0
              resources:
                requests: {cpu: "8", memory: 32Gi}
                limits: {cpu: "8", memory: 32Gi}
              env: *s3-env
              volumeMounts: *mounts
              lifecycle:
                preStop:
                  exec: {command: ["/bin/sh", "-c", "ray stop"]}
          volumes:
            - name: models
              persistentVolumeClaim: {claimName: trackref3d-models, readOnly: true}
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 8Gi}
    - groupName: gpu-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams:
        num-gpus: "1"
      template:
        metadata:
          labels:
            app.kubernetes.io/name: trackref3d
            app.kubernetes.io/component: ray-gpu-worker
        spec:
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: ghcr.io/trackref3d/trackref3d:0.1.0-gpu
              resources:
                requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
              env: *s3-env
              volumeMounts: *mounts
              lifecycle:
                preStop:
                  exec: {command: ["/bin/sh", "-c", "ray stop"]}
          volumes:
            - name: models
              persistentVolumeClaim: {claimName: trackref3d-models, readOnly: true}
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 12Gi}
