# What the RayCluster / RayJob manifests refer to: the S3 credentials Secret and the shared
# ReadWriteMany volume (eval database, reports; or the store itself on NFS/EFS/Filestore).
#   kubectl create secret generic poseconvgru-s3 --from-literal=AWS_ACCESS_KEY_ID=... \
#       --from-literal=AWS_SECRET_ACCESS_KEY=... --from-literal=AWS_DEFAULT_REGION=eu-central-1
#       [--from-literal=AWS_ENDPOINT_URL=http://minio.minio:9000]   # MinIO or another S3 server
# (or leave the Secret empty and give the pods' service account an IAM role: pyarrow's S3
# filesystem picks up either, as the AWS SDK does).
# And the Ray cluster's token (Ray 2.61 runs every cluster with token authentication; the
# manifests' authOptions give it to every pod, and `ray job submit` from outside needs it too):
#   kubectl create secret generic poseconvgru-ray-token --from-literal=auth_token=$(openssl rand -hex 32)
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: poseconvgru-shared
spec:
  accessModes: [ReadWriteMany]
  storageClassName: efs-sc        # any RWX class: EFS, Filestore, Azure Files, NFS
  resources:
    requests: {storage: 500Gi}
