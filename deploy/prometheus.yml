# Prometheus scrape config for a FewHug run.
# Every FewHug process serves /metrics on 127.0.0.1 at a free port and advertises the
# port in its liveliness token; `fewhug run` turns those into OUT/prometheus_targets.json
# every 2 s (file-based service discovery). Point `files:` at your run's folder.
#
#   prometheus --config.file=deploy/prometheus.yml --web.listen-address=127.0.0.1:9090
global:
  scrape_interval: 2s
  evaluation_interval: 5s

scrape_configs:
  - job_name: fewhug
    file_sd_configs:
      - files: ["runs/*/prometheus_targets.json"]
        refresh_interval: 5s
