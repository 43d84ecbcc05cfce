# KubeRay RayCluster: a long-lived Ray cluster on Kubernetes for interactive work and
# `ray job submit` (needs the KubeRay operator, ray.io/v1 CRDs, and the NVIDIA device plugin).
#   kubectl apply -f deploy/k8s/raycluster.yaml
#   kubectl port-forward svc/poseconvgru-head-svc 8265:8265
#   export RAY_AUTH_TOKEN=$(kubectl get secret poseconvgru-ray-token -o jsonpath='{.data.auth_token}' | base64 -d)
#   RAY_ADDRESS=http://127.0.0.1:8265 ray job submit --working-dir . -- \
#       python -m trainer.main --config configs/paper.toml --workers 8 --set scaling.use_gpu=true \
#       --store s3://my-bucket/shards/kitti --run-dir s3://my-bucket/runs/paper
# Shards and checkpoints: S3 (credentials from the `poseconvgru-s3` Secret as AWS_* variables),
# or a ReadWriteMany volume mounted at /shared on every pod (then plain /shared/... paths).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: poseconvgru
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  # Ray 2.61 runs every cluster with token authentication: KubeRay (>= 1.6) gives every pod
  # the token of this Secret (storage.yaml says how to make it), and clients use the same one.
  authOptions: {mode: token, secretName: poseconvgru-ray-token}
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"            # the head runs the driver and the eval service, no training worker
    template:
      spec:
        containers:
          - name: ray-head
            image: ghcr.io/example/poseconvgru:0.1.0   # the project's image (Ray 2.61, CUDA torch)
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
            envFrom:
              - secretRef: {name: poseconvgru-s3}
            volumeMounts:
              - {name: shared, mountPath: /shared}
        volumes:
          - name: shared
            persistentVolumeClaim: {claimName: poseconvgru-shared}
  workerGroupSpecs:
    - groupName: gpu
      replicas: 2
      minReplicas: 0
      maxReplicas: 4
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: ghcr.io/example/poseconvgru:0.1.0
              resources:
                # 4 GPUs per pod -> 2 pods = 8 Ray Train workers with scaling.use_gpu = true
                requests: {cpu: "32", memory: 128Gi, nvidia.com/gpu: "4"}
                limits: {cpu: "32", memory: 128Gi, nvidia.com/gpu: "4"}
              envFrom:
                - secretRef: {name: poseconvgru-s3}
              volumeMounts:
                - {name: shared, mountPath: /shared}
                - {name: dshm, mountPath: /dev/shm}   # NCCL and DataLoader workers need shm
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: poseconvgru-shared}
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 32Gi}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
