# PMP-DRL on one machine: the replay service, the learner and any number of actors.
#
#   docker compose up -d --build          # replay, learner, 1 actor (image built from deploy/)
#   docker compose logs -f learner        # progress: updates/s, replay fill, evaluations
#   docker compose up -d --scale actor=3  # 3 actors
#   docker compose down                   # keeps the volumes (`down -v` drops them)
#   docker compose --profile monitoring up -d   # also Prometheus (:9090) and Grafana (:3000)
#
# The CPU limits add up to the two cores of the reference machine with one actor; more actors
# share what the machine has. Settings are the services' environment variables (`pmp replay
# --help`, `pmp learner --help`, `pmp actor --help` list them all). See deploy/README.md for the rest
# (other machines, Kubernetes, the compose test).

# Healthchecks run `pmp health` against the port of the service's own PMP_LISTEN (`$$` is a
# literal `$` for the container's shell), so an override that moves a port needs no new check.
x-pmp: &pmp
  image: ${PMP_IMAGE:-pmp-drl:latest}
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      # explicit for podman-compose: buildah 1.28 does not see a stage named by an ARG default
      BINARIES: source
  restart: unless-stopped
  # SIGTERM starts a graceful shutdown: the replay writes its snapshot, the learner a checkpoint.
  stop_grace_period: 30s

# Tokens (SECURITY.md): the replay (or the learner, whichever starts first) creates a token
# table with a random token per role on the `auth` volume; both servers refuse calls without
# a token of the right role. Clients outside read theirs from the volume, e.g.
#   docker compose exec learner cat /var/lib/pmp/auth/reader.token > reader.token
#   pmp checkpoints list --learner http://127.0.0.1:50052 --token-file reader.token
x-server-auth: &server-auth
  PMP_AUTH_TOKENS: /var/lib/pmp/auth/tokens
  PMP_AUTH_INIT: "true"

# TLS (SECURITY.md): the replay (or the learner, whichever starts first) makes a development
# CA and one server certificate (for replay, learner, localhost and 127.0.0.1) on the `tls`
# volume (`--tls-init`, as `pmp certs` does); the servers speak TLS only and every client
# checks them against that CA. Clients outside fetch it from the volume, e.g.
#   docker compose exec learner cat /var/lib/pmp/tls/ca.pem > ca.pem
#   pmp status --learner https://127.0.0.1:50052 --tls-ca ca.pem --token-file reader.token
# With certificates of your own, mount them instead and drop PMP_TLS_INIT.
x-server-tls: &server-tls
  PMP_TLS_CERT: /var/lib/pmp/tls/server.pem
  PMP_TLS_KEY: /var/lib/pmp/tls/server.key
  PMP_TLS_INIT: "true"
  PMP_TLS_CA: /var/lib/pmp/tls/ca.pem

services:
  replay:
    <<: *pmp
    command: ["replay"]
    environment:
      PMP_LISTEN: 0.0.0.0:50051
      PMP_METRICS_LISTEN: 0.0.0.0:9101
      PMP_REPLAY_CAPACITY: "100000"
      PMP_REPLAY_SNAPSHOT: /var/lib/pmp/replay/snapshot
      <<: [*server-auth, *server-tls]
    volumes:
      - replay-data:/var/lib/pmp/replay
      - auth:/var/lib/pmp/auth
      - tls:/var/lib/pmp/tls
    ports:
      - "50051:50051"
      - "9101:9101"
    healthcheck:
      test: ["CMD-SHELL", "pmp health https://127.0.0.1:$${PMP_LISTEN##*:}"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 10s
    cpus: 0.25

  learner:
    <<: *pmp
    command: ["learner"]
    environment:
      PMP_LISTEN: 0.0.0.0:50052
      PMP_METRICS_LISTEN: 0.0.0.0:9102
      PMP_REPLAY_ADDR: https://replay:50051
      PMP_OUT: /var/lib/pmp/learner
      PMP_CACHE: /var/lib/pmp/learner/cache
      PMP_TORCH_THREADS: "1"
      <<: [*server-auth, *server-tls]
      # the learner samples and resets the replay: the admin role
      PMP_TOKEN_FILE: /var/lib/pmp/auth/admin.token
      PMP_TOKEN_FILE_WAIT_S: "60"
    volumes:
      - learner-data:/var/lib/pmp/learner
      - auth:/var/lib/pmp/auth
      - tls:/var/lib/pmp/tls
    ports:
      - "50052:50052"
      - "9102:9102"
    depends_on:
      replay:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "pmp health https://127.0.0.1:$${PMP_LISTEN##*:}"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 20s
    cpus: 1.0

  # Scalable: no container_name and no published host port. Each actor's id defaults to its
  # hostname (the container id here) and pid; its metrics are on port 9103 inside the network.
  actor:
    <<: *pmp
    command: ["actor"]
    # an actor exits 0 once the learner's curriculum is done; restarting it would only hear
    # "finished" again
    restart: on-failure
    environment:
      PMP_REPLAY_ADDR: https://replay:50051
      PMP_LEARNER_ADDR: https://learner:50052
      PMP_ENVS: "16"
      PMP_METRICS_LISTEN: 0.0.0.0:9103
      PMP_TORCH_THREADS: "1"
      PMP_TOKEN_FILE: /var/lib/pmp/auth/actor.token
      PMP_TLS_CA: /var/lib/pmp/tls/ca.pem
      # the token and the CA the servers make (waited for, as the servers start beside it)
      PMP_TOKEN_FILE_WAIT_S: "60"
    volumes:
      - auth:/var/lib/pmp/auth:ro
      - tls:/var/lib/pmp/tls:ro
    expose:
      - "9103"
    depends_on:
      replay:
        condition: service_healthy
      learner:
        condition: service_healthy
    cpus: 0.75

  # The `monitoring` profile (`docker compose --profile monitoring up -d`): Prometheus on
  # http://localhost:9090 scraping the replay, the learner and every actor replica
  # (deploy/monitoring/prometheus.yml), and Grafana on http://localhost:3000 with the "PMP-DRL
  # training" dashboard provisioned from deploy/monitoring/grafana (open to viewers without a
  # login; admin/admin to edit). Both images come from Docker Hub.
  prometheus:
    image: docker.io/prom/prometheus:v2.53.2
    profiles: ["monitoring"]
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./deploy/monitoring/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - replay
      - learner
    restart: unless-stopped
    cpus: 0.25

  grafana:
    image: docker.io/grafana/grafana:11.2.2
    profiles: ["monitoring"]
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/pmp-drl.json
    volumes:
      - ./deploy/monitoring/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/monitoring/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped
    cpus: 0.25

volumes:
  replay-data:
  learner-data:
  auth:
  tls:
  prometheus-data:
  grafana-data:
