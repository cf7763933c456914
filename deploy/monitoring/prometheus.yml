# Prometheus for the compose file's `monitoring` profile (`docker compose --profile monitoring
# up`): scrapes the replay, the learner and every actor replica on the compose network.
# The ports are the services' PMP_METRICS_LISTEN in compose.yaml (tests/tests/deploy.rs checks).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: replay
    static_configs:
      - targets: ["replay:9101"]
  - job_name: learner
    static_configs:
      - targets: ["learner:9102"]
  # Actors are scaled (`--scale actor=N`) and have no fixed names: the compose network's DNS
  # answers `actor` with every replica's address.
  - job_name: actor
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9103
        refresh_interval: 10s
