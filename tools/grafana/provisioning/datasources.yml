# Grafana provisioning: the Prometheus that scrapes both khe-stage processes.
apiVersion: 1
datasources:
  - name: khe-stage Prometheus
    uid: khe-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
