# Model weights for the perception backends. Nothing is downloaded at run time (HF_HUB_OFFLINE=1
# in the image), so the weights live on a volume that every Ray pod mounts read-only at /models,
# and the backend specs name folders on it:
#   --detector florence2:/models/Florence-2-large --segmenter sam2:/models/sam2.1-hiera-large
#
# ReadWriteMany lets the loader pod below fill the volume while Ray pods read it; pick a storage
# class that offers it (NFS, EFS, Filestore, CephFS, Azure Files). deploy/README.md shows how to
# copy the weights in.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: trackref3d-models
  labels:
    app.kubernetes.io/name: trackref3d
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
---
# A pod that mounts the volume writable, to `kubectl cp` weights into. Delete it when done:
#   kubectl delete pod trackref3d-models-loader
apiVersion: v1
kind: Pod
metadata:
  name: trackref3d-models-loader
  labels:
    app.kubernetes.io/name: trackref3d
spec:
  restartPolicy: Never
  securityContext:
    fsGroup: 100  # the image's user is ray (uid 1000) in group users (gid 100)
  containers:
    - name: loader
      image: ghcr.io/trackref3d/trackref3d:0.1.0
      command: ["sleep", "86400"]
      resources:
        requests: {cpu: 250m, memory: 512Mi}
        limits: {cpu: "1", memory: 1Gi}
      volumeMounts:
        - name: models
          mountPath: /models
  volumes:
    - name: models
      persistentVolumeClaim:
        claimName: trackref3d-models
