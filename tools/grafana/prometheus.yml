# Prometheus scrape config for the stage PC: both processes on loopback.
global:
  scrape_interval: 1s
  evaluation_interval: 1s
rule_files:
  - alerts.yml  # khe-stage's alerting rules (detection, latch, miss rate, controller down, no cycles)
scrape_configs:
  - job_name: khe-stage-daemon
    static_configs:
      - targets: ["127.0.0.1:9108"]
  - job_name: khe-stage-controller
    static_configs:
      - targets: ["127.0.0.1:9109"]
