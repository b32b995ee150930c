# Prometheus scrape config for the stage PC: both processes on loopback.
global:
  scrape_interval: 1s
  evaluation_interval: 1s
scrape_configs:
  - job_name: khe-stage-daemon
    static_configs:
      - targets: ["127.0.0.1:9108"]
  - job_name: khe-stage-controller
    static_configs:
      - targets: ["127.0.0.1:9109"]
