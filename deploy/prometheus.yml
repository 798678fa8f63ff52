# Prometheus scrape config for a FewHug run.
# Every FewHug process serves /metrics on 127.0.0.1 at a free port and advertises the
# port in its liveliness token; `fewhug run` turns those into OUT/prometheus_targets.json
# every 2 s (file-based service discovery), keeping each process it started while the run lives
# (one dead or hung reads up == 0). Point `files:` at your runs' folders, one entry each:
# Prometheus globs only the file name, never a directory (`runs/*/...` is rejected). Paths here
# are relative to this file's folder (deploy/), not to where Prometheus starts: the path below is
# the README main job's OUT (runs/four_rooms in the checkout). From the checkout:
#
#   prometheus --config.file=deploy/prometheus.yml --web.listen-address=127.0.0.1:9090
global:
  scrape_interval: 2s
  evaluation_interval: 5s

rule_files: [alerts.yml]  # relative to this file; unit tests: promtool test rules deploy/alerts_test.yml

scrape_configs:
  - job_name: fewhug
    file_sd_configs:
      - files: ["../runs/four_rooms/prometheus_targets.json"]
        refresh_interval: 5s
