# Loads the dashboards in /etc/grafana/dashboards (deploy/monitoring/grafana/dashboards).
apiVersion: 1
providers:
  - name: pmp
    folder: PMP-DRL
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards
