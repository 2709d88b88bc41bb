# Train one referring field per published scene of a dataset, as a KubeRay RayJob: KubeRay creates
# the Ray cluster below, submits the entrypoint from a submitter pod, and deletes the cluster when
# the job ends (shutdownAfterJobFinishes). To run on the standing cluster of raycluster.yaml
# instead, replace rayClusterSpec with
#   clusterSelector:
#     ray.io/cluster: trackref3d
# and drop shutdownAfterJobFinishes / ttlSecondsAfterFinished (KubeRay deletes only clusters it
# created). deploy/README.md explains the options.
#
#   kubectl apply -f deploy/kuberay/rayjob-train.yaml
#   kubectl get rayjob trackref3d-train -w
#   kubectl logs -f job/trackref3d-train
#
# The job trains a field for every scene published under s3://my-bucket/datasets/v1/ (the output
# of rayjob-label.yaml) and writes them to s3://my-bucket/datasets/v1/_fields/. Fields already there
# are kept unless --overwrite is given, so a retry (backoffLimit) trains only the missing ones.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: trackref3d-train
  labels:
    app.kubernetes.io/name: trackref3d
    app.kubernetes.io/component: train
spec:
  # One task per scene, 4 CPUs each: two scenes at a time per cpu-workers pod. Training on GPUs
  # instead: --gpus-per-task 1 --cpus-per-task 4, and raise gpu-workers' replicas.
  entrypoint: >-
    python /app/jobs/train_fields.py
    --datasets s3://my-bucket/datasets/v1
    --out s3://my-bucket/datasets/v1/_fields
    --epochs 3
    --seed 0
    --cpus-per-task 4
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  # A failed attempt is retried on a new cluster; fields already written are kept.
  backoffLimit: 1
  submissionMode: K8sJobMode
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: ghcr.io/trackref3d/trackref3d:0.1.0
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {cpu: "1", memory: 1Gi}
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
  rayClusterSpec:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true
    autoscalerOptions:
      upscalingMode: Default
      idleTimeoutSeconds: 120
      resources:
        requests: {cpu: 500m, memory: 512Mi}
        limits: {cpu: 500m, memory: 512Mi}
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-cpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/trackref3d/trackref3d:0.1.0
              ports:
                - {name: gcs-server, containerPort: 6379}
                - {name: dashboard, containerPort: 8265}
                - {name: client, containerPort: 10001}
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              env: *s3-env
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
        replicas: 4
        minReplicas: 0
        maxReplicas: 16
        rayStartParams: {}
        template:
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
        maxReplicas: 4
        rayStartParams:
          num-gpus: "1"
        template:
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
