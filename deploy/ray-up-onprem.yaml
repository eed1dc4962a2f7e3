# `ray up deploy/ray-up-onprem.yaml`: an on-prem cluster of lab machines (provider: local).
# The arena PC is not among worker_ips: it joins by itself (systemd) with the arena resource:
#   RAY_AUTH_MODE=token ray start --address=HEAD:6379 --resources='{"arena": 1}' --block
cluster_name: racing
provider:
  type: local
  head_ip: 10.0.0.10
  worker_ips: [10.0.0.11, 10.0.0.12]
auth:
  ssh_user: racing
  ssh_private_key: ~/.ssh/id_ed25519
max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 30
file_mounts:
  "~/.ray/auth_token": "~/.ray/auth_token"
  "/opt/racing": "."
setup_commands:
  - cd /opt/racing && make install
head_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --head --port=6379 --num-cpus=0 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379
