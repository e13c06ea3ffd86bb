# A Ray cluster for chid-generate on machines you already have (Ray's on-premise launcher).
# docs/dataset.md#past-one-machine-ray says how to use it. From the repository root, on the
# machine that launches (needs `pip install "ray[default]"` there and SSH to every node):
#
#   ray up docs/ray-cluster.yaml
#   ray exec docs/ray-cluster.yaml 'cd ~/chid-toolkit && ~/chid-venv/bin/chid-generate \
#       --split train --out ~/chid-train.h5 --backend ray --address auto'
#   ray rsync-down docs/ray-cluster.yaml '~/chid-train.h5' .
#   ray down docs/ray-cluster.yaml
#
# The addresses are placeholders (a documentation range): put your machines' here.
cluster_name: chid

provider:
  type: local
  head_ip: 192.0.2.10
  worker_ips: [192.0.2.11, 192.0.2.12]

auth:
  ssh_user: chid
  ssh_private_key: ~/.ssh/id_ed25519

# Every node runs the same Python, Ray and chid-toolkit: Ray refuses a driver or node of
# another Ray version.
file_mounts:
  ~/chid-toolkit: .

setup_commands:
  - python3 -m venv ~/chid-venv
  - ~/chid-venv/bin/pip install -e "$HOME/chid-toolkit[ray]"

head_start_ray_commands:
  - ~/chid-venv/bin/ray stop
  - ~/chid-venv/bin/ray start --head --port=6379 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ~/chid-venv/bin/ray stop
  - ~/chid-venv/bin/ray start --address=$RAY_HEAD_IP:6379
