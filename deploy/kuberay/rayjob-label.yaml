# Label scenes as a KubeRay RayJob: KubeRay creates the Ray cluster below, submits the entrypoint
# with `ray job submit` from a submitter pod, and deletes the cluster when the job ends
# (shutdownAfterJobFinishes). To run on the standing cluster of raycluster.yaml instead, replace
# rayClusterSpec with
#   clusterSelector:
#     ray.io/cluster: trackref3d
# and drop shutdownAfterJobFinishes / ttlSecondsAfterFinished (KubeRay deletes only clusters it
# created). deploy/README.md explains the options.
#
#   kubectl apply -f deploy/kuberay/rayjob-label.yaml
#   kubectl get rayjob trackref3d-label -w
#   kubectl logs -f job/trackref3d-label        # the submitter follows the job's logs
#
# The job reads every scene under s3://my-bucket/captures/ (one sub-folder per scene) and
# publishes s3://my-bucket/datasets/v1/<scene id>/. Its per-view cache (s3://my-bucket/datasets/v1/_cache/)
# survives the cluster, so a retry (backoffLimit) or a re-apply resumes where the last run stopped.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: trackref3d-label
  labels:
    app.kubernetes.io/name: trackref3d
    app.kubernetes.io/component: label
spec:
  # Three perception pools (detector, segmenter, captioner) of 2 actors each at half a GPU:
  # 3 GPUs, so 3 gpu-workers pods; the driver runs on the head.
  entrypoint: >-
    python /app/jobs/label_scenes.py
    --scenes s3://my-bucket/captures/
    --out s3://my-bucket/datasets
    --dataset v1
    --detector florence2:/models/Florence-2-large
    --segmenter sam2:/models/sam2.1-hiera-large
    --captioner florence2:/models/Florence-2-large
    --tracker gaussian
    --batch-size 4
    --workers 2
    --cpus-per-worker 2
    --gpus-per-worker 0.5
    --max-failed-views 5
    --retries 2
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  # A failed attempt is retried on a new cluster; published scenes and cached views are skipped.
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
        replicas: 1
        minReplicas: 0
        maxReplicas: 4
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
        replicas: 3
        minReplicas: 0
        maxReplicas: 8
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
