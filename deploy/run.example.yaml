# /etc/fewhug/run.yaml: one file, read by every FewHug process of a run.
env: four_rooms
method: fewhug
seed: 0
budget_steps: 100000
out: /var/lib/fewhug/runs/four_rooms
bus:
  connect: tls/router.example.org:7447   # every process connects here, over mutual TLS (deploy/README.md, "TLS")
  run_id: four-rooms-0
  actors: 2                              # used by `fewhug run` only
  envs_per_actor: 4
  tls_dir: /etc/fewhug/tls               # ca.pem and this host's users' .pem/.key
  credentials: /etc/fewhug/credentials.json  # this host's lines only (deploy/README.md, "Identities per host")
