# Ray cluster launcher (VMs/cloud): `ray up cluster/launcher.yaml`, then
# `RAY_ADDRESS=http://127.0.0.1:8265 ray dashboard cluster/launcher.yaml &` and jobs/submit.sh.
cluster_name: omnipq
max_workers: 4
upscaling_speed: 1.0
idle_timeout_minutes: 10

docker:
  # docker/Dockerfile, pushed to a registry the VMs can pull from (a tag built only on
  # your machine cannot be pulled): e.g. docker tag omnipq:cpu <registry>/omnipq:cpu.
  image: <registry>/omnipq:cpu  # <registry>/omnipq:gpu for GPU workers
  container_name: omnipq
  pull_before_run: true

provider:
  type: aws
  region: us-east-1
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # The head runs the GCS, dashboard/job server and the driver; no training on it.
    resources: {"CPU": 0}
    node_config: {InstanceType: m6i.xlarge}
  cpu_worker:
    # Train workers (cpus_per_worker), Ray Data tasks (cpus_per_data_task), GMF actors.
    min_workers: 1
    max_workers: 4
    resources: {}
    node_config: {InstanceType: c6i.4xlarge}
  gpu_worker:
    min_workers: 0
    max_workers: 2
    resources: {}
    node_config: {InstanceType: g5.2xlarge}
    docker:
      worker_image: <registry>/omnipq:gpu

head_node_type: head

head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --metrics-export-port=8080 --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379 --metrics-export-port=8080
