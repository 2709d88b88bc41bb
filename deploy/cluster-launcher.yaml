# trackref3d on EC2 with the Ray cluster launcher (no Kubernetes):
#
#   ray up deploy/cluster-launcher.yaml            # start the head; the autoscaler adds workers
#   ray dashboard deploy/cluster-launcher.yaml     # forwards the dashboard to 127.0.0.1:8265
#   ray job submit --address http://127.0.0.1:8265 -- python /app/jobs/label_scenes.py ...
#   ray down deploy/cluster-launcher.yaml
#
# Every node runs the trackref3d image in Docker (CPU image on the head and CPU workers, GPU
# image on GPU workers), so setup_commands install nothing: the project and its pinned
# dependencies are in the image.
#
# Every node boots AWS's Deep Learning Base OSS Nvidia Driver AMI (Ubuntu 22.04: Docker, the NVIDIA
# driver and container toolkit, the AWS CLI), looked up at launch through its public SSM parameter,
# so no AMI id is written here. Ray adds --runtime=nvidia on nodes with GPUs and sizes /dev/shm.
#
# Before `ray up`, in your AWS account:
#   - an instance profile named trackref3d-s3 whose role may read and write your bucket (the
#     workers use it for S3 and for the model sync below; the head gets Ray's default profile,
#     ray-autoscaler-v1, which may use S3 too);
#   - the model weights under s3://my-bucket/models/ (Florence-2-large/, sam2.1-hiera-large/ ...):
#     initialization_commands copy them to /mnt/models on each node, mounted at /models.
# With an S3-compatible server instead of AWS S3, add "--env TRACKREF3D_S3_ENDPOINT_URL=http://HOST:9000"
# to run_options and give credentials as that server expects (deploy/README.md).
cluster_name: trackref3d

max_workers: 20
upscaling_speed: 1.0
idle_timeout_minutes: 5

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  image: ghcr.io/trackref3d/trackref3d:0.1.0
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - -v /mnt/models:/models:ro

available_node_types:
  ray.head.default:
    # Job drivers and the GCS; no tasks or actors (CPU: 0).
    resources: {CPU: 0}
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: resolve:ssm:/aws/service/deeplearning/ami/x86_64/base-oss-nvidia-driver-gpu-ubuntu-22.04/latest/ami-id
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
  ray.worker.cpu:
    # Tracking, consensus, field training.
    min_workers: 0
    max_workers: 16
    resources: {}
    node_config:
      InstanceType: m6i.4xlarge
      ImageId: resolve:ssm:/aws/service/deeplearning/ami/x86_64/base-oss-nvidia-driver-gpu-ubuntu-22.04/latest/ami-id
      IamInstanceProfile: {Name: trackref3d-s3}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
  ray.worker.gpu:
    # The perception pools of label_scenes.py; one A10G (24 GB) per node.
    min_workers: 0
    max_workers: 4
    resources: {}
    docker:
      worker_image: ghcr.io/trackref3d/trackref3d:0.1.0-gpu
    node_config:
      InstanceType: g5.2xlarge
      ImageId: resolve:ssm:/aws/service/deeplearning/ami/x86_64/base-oss-nvidia-driver-gpu-ubuntu-22.04/latest/ami-id
      IamInstanceProfile: {Name: trackref3d-s3}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}

head_node_type: ray.head.default

file_mounts: {}

# On each host, before Docker starts: the model weights from S3 to /mnt/models (the AMI's AWS CLI,
# the node's instance profile). A restarted node copies only what changed.
initialization_commands:
  - sudo mkdir -p /mnt/models && sudo chown "$(id -u):$(id -g)" /mnt/models
  - aws s3 sync --only-show-errors s3://my-bucket/models/ /mnt/models/

# The image already holds the project and Ray 2.61.0.
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076 --disable-usage-stats
