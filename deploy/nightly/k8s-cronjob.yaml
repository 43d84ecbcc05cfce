# Kubernetes: a CronJob that submits the nightly evaluation as a KubeRay RayJob every night.
# Needs the KubeRay operator (RayJob CRD, ray.io/v1). The RayJob starts a small Ray cluster,
# runs `evaluate nightly` on it as the job's entrypoint, and is deleted 1 h after it ends; its
# status (SUCCEEDED / FAILED, exit 3 = regression) is what alerting watches.
# kubectl apply -f deploy/nightly/k8s-cronjob.yaml
apiVersion: v1
kind: ServiceAccount
metadata:
  name: poseconvgru-nightly
---
apiVersion: rbac.authorization.k8s.io/v1
kind: Role
metadata:
  name: poseconvgru-nightly
rules:
  - apiGroups: ["ray.io"]
    resources: ["rayjobs"]
    verbs: ["create", "get", "list"]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: RoleBinding
metadata:
  name: poseconvgru-nightly
subjects:
  - kind: ServiceAccount
    name: poseconvgru-nightly
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: Role
  name: poseconvgru-nightly
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: poseconvgru-nightly
data:
  rayjob.yaml: |
    apiVersion: ray.io/v1
    kind: RayJob
    metadata:
      generateName: poseconvgru-nightly-
    spec:
      entrypoint: evaluate nightly --config /etc/poseconvgru/nightly.toml
      shutdownAfterJobFinishes: true
      ttlSecondsAfterFinished: 3600
      rayClusterSpec:
        authOptions: {mode: token, secretName: poseconvgru-ray-token}   # Ray 2.61: every cluster
        headGroupSpec:
          rayStartParams: {}
          template:
            spec:
              containers:
                - name: ray-head
                  image: ghcr.io/example/poseconvgru:0.1.0   # the project's image
                  resources:
                    requests: {cpu: "4", memory: 16Gi}
                    limits: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
                  volumeMounts:
                    - {name: shared, mountPath: /shared}
                    - {name: state, mountPath: /var/lib/poseconvgru}
                    - {name: config, mountPath: /etc/poseconvgru}
              volumes:
                - name: shared
                  persistentVolumeClaim: {claimName: poseconvgru-shared}
                - name: state
                  persistentVolumeClaim: {claimName: poseconvgru-eval}
                - name: config
                  configMap: {name: poseconvgru-nightly-config}
---
apiVersion: batch/v1
kind: CronJob
metadata:
  name: poseconvgru-nightly
spec:
  schedule: "30 2 * * *"
  concurrencyPolicy: Forbid
  jobTemplate:
    spec:
      backoffLimit: 1
      template:
        spec:
          serviceAccountName: poseconvgru-nightly
          restartPolicy: Never
          containers:
            - name: submit
              image: bitnami/kubectl:latest
              command: ["kubectl", "create", "-f", "/rayjob/rayjob.yaml"]
              volumeMounts:
                - {name: rayjob, mountPath: /rayjob}
          volumes:
            - name: rayjob
              configMap: {name: poseconvgru-nightly}
