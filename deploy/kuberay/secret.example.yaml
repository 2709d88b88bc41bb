# Object-storage credentials for every trackref3d pod (Ray head, workers, RayJob submitters).
# The manifests read these keys through secretKeyRef; nothing else in deploy/ holds a credential.
#
# Prefer creating the Secret from the command line, so no key is ever written to a file:
#
#   kubectl create secret generic trackref3d-s3 \
#     --from-literal=access-key-id="$AWS_ACCESS_KEY_ID" \
#     --from-literal=secret-access-key="$AWS_SECRET_ACCESS_KEY" \
#     --from-literal=endpoint-url=http://minio.minio.svc.cluster.local:9000 \
#     --from-literal=region=us-east-1
#
# or copy this file out of the repository, put your values in, and `kubectl apply -f` the copy.
# The values below are AWS's documented example credentials: they open nothing.
#
# endpoint-url and region are optional: leave endpoint-url out for AWS S3 itself, and set it for
# MinIO, Ceph RGW or any other S3-compatible server (it becomes TRACKREF3D_S3_ENDPOINT_URL).
apiVersion: v1
kind: Secret
metadata:
  name: trackref3d-s3
  labels:
    app.kubernetes.io/name: trackref3d
type: Opaque
stringData:
  access-key-id: AKIAIOSFODNN7EXAMPLE
  secret-access-key: wJalrXUtnFEMI/K7MDENG/bPxRfiCYEXAMPLEKEY
  endpoint-url: http://minio.minio.svc.cluster.local:9000
  region: us-east-1
