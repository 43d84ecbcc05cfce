# Ray cluster launcher config (`ray up`): one CPU head, up to 4 GPU worker nodes on AWS.
#   ray up deploy/cluster/ray-cluster-aws.yaml          # start (or update) the cluster
#   ray dashboard deploy/cluster/ray-cluster-aws.yaml   # forward the dashboard + job port 8265
#   RAY_ADDRESS=http://127.0.0.1:8265 ray job submit --working-dir . -- \
#       python -m trainer.main --config configs/paper.toml --workers 8 --set scaling.use_gpu=true \
#       --store s3://my-bucket/shards/kitti --run-dir s3://my-bucket/runs/paper
#   ray down deploy/cluster/ray-cluster-aws.yaml
# Shards and checkpoints live on S3 (pyarrow.fs URIs): every node reads the store and Ray Train
# persists each epoch_NNNN there, so no node's disk holds anything the run needs. The nodes get
# S3 access from the instance profile below (no keys in files). See docs/deploy.md.
cluster_name: poseconvgru
# Ray 2.61 runs every cluster with token authentication: `ray up` ships this machine's token
# (RAY_AUTH_TOKEN, or ~/.ray/auth_token, made if missing) to every node, so the `ray job
# submit` above, from this machine, holds the cluster's token.
auth_mode: token
max_workers: 4
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: eu-central-1
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # the driver, the eval service and Ray's control plane: no GPU
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: ami-0123456789abcdef0   # a Deep Learning AMI (Ubuntu 22.04) of your region
      IamInstanceProfile: {Name: poseconvgru-s3}
      BlockDeviceMappings:
        - {DeviceName: /dev/sda1, Ebs: {VolumeSize: 200}}
    resources: {CPU: 0}   # schedule no training worker on the head
  gpu:
    # 4 x A10G per node -> 2 nodes = the 8 Ray Train workers of the example (one GPU each)
    min_workers: 0
    max_workers: 4
    node_config:
      InstanceType: g5.12xlarge
      ImageId: ami-0123456789abcdef0
      IamInstanceProfile: {Name: poseconvgru-s3}
      BlockDeviceMappings:
        - {DeviceName: /dev/sda1, Ebs: {VolumeSize: 200}}
    resources: {}
head_node_type: head

file_mounts: {}
setup_commands:
  # the project and its pinned dependencies; CUDA torch comes from the AMI's Python
  - python3 -m pip install -q --upgrade pip
  - python3 -m pip install -q "poseconvgru @ git+https://github.com/example/poseconvgru.git@main"

head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
