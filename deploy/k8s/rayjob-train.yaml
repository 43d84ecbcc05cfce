# KubeRay RayJob: one training run on a cluster of its own, torn down when the run ends.
#   kubectl create -f deploy/k8s/rayjob-train.yaml
#   kubectl get rayjobs -w                      # jobStatus: RUNNING -> SUCCEEDED / FAILED
#   kubectl logs -f job/<rayjob name>           # the submitter pod: the driver's progress lines
# The entrypoint is the same command a user types under `ray job submit`. Epoch checkpoints
# land in s3://my-bucket/runs/paper/epoch_NNNN; resubmitting the same job resumes from the
# newest valid one. The eval service scores each checkpoint while training runs ([eval] db must
# be on a shared volume: SQLite needs a real file system, not S3).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  generateName: poseconvgru-train-
spec:
  entrypoint: >-
    python -m trainer.main --config configs/paper.toml --workers 8
    --set scaling.use_gpu=true --set runtime.bf16=true --set runtime.channels_last=true
    --set 'eval.db="/shared/eval/eval.sqlite"'
    --store s3://my-bucket/shards/kitti --run-dir s3://my-bucket/runs/paper
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 86400
  backoffLimit: 0                 # Ray Train's own FailureConfig retries failed workers
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions: {mode: token, secretName: poseconvgru-ray-token}   # Ray 2.61: every cluster
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/example/poseconvgru:0.1.0
              workingDir: /opt/poseconvgru   # the image holds the project (configs/ included)
              resources:
                requests: {cpu: "8", memory: 32Gi}
                limits: {cpu: "8", memory: 32Gi}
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
        minReplicas: 2
        maxReplicas: 2
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: ghcr.io/example/poseconvgru:0.1.0
                workingDir: /opt/poseconvgru
                resources:
                  requests: {cpu: "32", memory: 128Gi, nvidia.com/gpu: "4"}
                  limits: {cpu: "32", memory: 128Gi, nvidia.com/gpu: "4"}
                envFrom:
                  - secretRef: {name: poseconvgru-s3}
                volumeMounts:
                  - {name: shared, mountPath: /shared}
                  - {name: dshm, mountPath: /dev/shm}
            volumes:
              - name: shared
                persistentVolumeClaim: {claimName: poseconvgru-shared}
              - name: dshm
                emptyDir: {medium: Memory, sizeLimit: 32Gi}
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
