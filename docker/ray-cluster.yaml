# `ray up docker/ray-cluster.yaml` launcher config (AWS shown). Storage: an EFS (NFS) file
# system mounted at /mnt/hilq on every node (initialization_commands), passed as --storage.
# Security: every node runs with token authentication (RAY_AUTH_MODE=token; generate the token
# once with `ray get-auth-token --generate` and store it at ~/.ray/auth_token on your machine,
# which file_mounts copies to every node), and the dashboard / job API listens on the head's
# localhost only: reach it through the SSH tunnel that `ray dashboard` opens. Then:
#   ray dashboard docker/ray-cluster.yaml &      # forwards 127.0.0.1:8265 to the head
#   ray job submit --address http://127.0.0.1:8265 -- \
#       hilq run tune_configs/cluster.yaml --address auto --storage /mnt/hilq
cluster_name: hilq
max_workers: 16
upscaling_speed: 1.0
docker:
  image: ghcr.io/hilq/hilq:0.1.0  # built from docker/Dockerfile (rayproject/ray:2.61.0-py311-cpu)
  container_name: hilq
  pull_before_run: true
  run_options: ["-v /mnt/hilq:/mnt/hilq", "-e RAY_AUTH_MODE=token"]
provider:
  type: aws
  region: us-west-2
auth:
  ssh_user: ubuntu
available_node_types:
  head:
    resources: {CPU: 0}
    node_config: {InstanceType: m6i.xlarge}
  cpu_worker:
    min_workers: 1
    max_workers: 16
    resources: {}
    node_config: {InstanceType: c6i.2xlarge}
head_node_type: head
file_mounts:
  "~/.ray/auth_token": "~/.ray/auth_token"  # the cluster's shared secret (never commit it)
initialization_commands:
  # EFS id of your shared file system; the container sees it through run_options below.
  - sudo mkdir -p /mnt/hilq && sudo mount -t nfs4 -o nfsvers=4.1 fs-XXXXXXXX.efs.us-west-2.amazonaws.com:/ /mnt/hilq
setup_commands: []
head_start_ray_commands:
  - ray start --head --port=6379 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray start --address=$RAY_HEAD_IP:6379
