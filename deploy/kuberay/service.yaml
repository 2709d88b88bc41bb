# The trackref3d job service beside the RayCluster in raycluster.yaml: it submits jobs to the head's
# Jobs API (trackref3d-head-svc:8265), keeps its records in SQLite on a volume (or point
# TRACKREF3D_SERVICE_DATABASE_URL at a server database), and serves the API and dashboard on 8000.
#
#   kubectl apply -f deploy/kuberay/service.yaml
#   kubectl exec deploy/trackref3d-service -- trackref3d token create --prefix s3://my-bucket/team-a/
#   kubectl port-forward svc/trackref3d-service 8000:8000   # then http://127.0.0.1:8000/dashboard/
#
# Put TLS in front of it (an Ingress) before exposing it beyond the cluster: tokens travel in headers.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: trackref3d-service-state
  labels:
    app.kubernetes.io/name: trackref3d-service
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: trackref3d-service
  labels:
    app.kubernetes.io/name: trackref3d-service
spec:
  replicas: 1  # one writer of the SQLite file; with a server database more replicas are fine
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: trackref3d-service
  template:
    metadata:
      labels:
        app.kubernetes.io/name: trackref3d-service
    spec:
      containers:
        - name: service
          image: ghcr.io/trackref3d/trackref3d:0.1.0
          command: [trackref3d, serve, --host, 0.0.0.0, --port, "8000", --ray-address, "http://trackref3d-head-svc:8265",
                    --max-running-jobs, "4"]
          env:
            - name: TRACKREF3D_HOME  # service.db lives here
              value: /state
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
          ports:
            - {name: http, containerPort: 8000}
          readinessProbe:
            httpGet: {path: /v1/health, port: 8000}
            periodSeconds: 10
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - {name: state, mountPath: /state}
      volumes:
        - name: state
          persistentVolumeClaim:
            claimName: trackref3d-service-state
---
apiVersion: v1
kind: Service
metadata:
  name: trackref3d-service
  labels:
    app.kubernetes.io/name: trackref3d-service
spec:
  selector:
    app.kubernetes.io/name: trackref3d-service
  ports:
    - {name: http, port: 8000, targetPort: 8000}
