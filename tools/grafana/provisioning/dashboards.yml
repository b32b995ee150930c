# Grafana provisioning: load the khe-stage dashboard from this folder's parent.
apiVersion: 1
providers:
  - name: khe-stage
    folder: khe-stage
    type: file
    options:
      path: /opt/khe-stage/tools/grafana
