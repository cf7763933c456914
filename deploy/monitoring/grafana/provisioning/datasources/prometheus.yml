# The Prometheus of the compose `monitoring` profile, as Grafana's default data source.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: pmp-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
