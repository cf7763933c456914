# Override of the root compose.yaml for scripts/compose-test.sh (`make test-compose`):
#
#   podman-compose -p pmp-test -f compose.yaml -f deploy/compose.test.yml up -d --no-build
#
# - host networking, every server on 127.0.0.1 with ports of its own (55051/55052 gRPC,
#   59101-59104 metrics) that stay clear of the defaults a developer may be running;
# - two actors as two services with fixed ids and metrics ports: under host networking every
#   container has the host's hostname and pid 1, so the default id (hostname + pid) would
#   collide, and podman-compose 1.0 has no `--scale`;
# - the locally built test image, no restarts (a crash fails the test instead of looping),
#   small settings for a short run on two cores.
#
# Lists are not overridden here on purpose: podman-compose appends lists of an override
# (`command`, `ports`, `healthcheck.test`) where docker compose replaces them. The healthchecks
# of compose.yaml follow PMP_LISTEN, and published ports are ignored under host networking.

x-test-actor-env: &test-actor-env
  PMP_REPLAY_ADDR: https://127.0.0.1:55051
  PMP_LEARNER_ADDR: https://127.0.0.1:55052
  PMP_ENVS: "4"
  PMP_TORCH_THREADS: "1"
  PMP_LOG: info
  PMP_TOKEN_FILE: /var/lib/pmp/auth/actor.token
  PMP_TLS_CA: /var/lib/pmp/tls/ca.pem
  PMP_TOKEN_FILE_WAIT_S: "60"

services:
  replay:
    image: localhost/pmp-drl:test
    network_mode: host
    restart: "no"
    environment:
      PMP_LISTEN: 127.0.0.1:55051
      PMP_METRICS_LISTEN: 127.0.0.1:59101
      PMP_REPLAY_CAPACITY: "20000"
      PMP_LOG: info

  learner:
    image: localhost/pmp-drl:test
    network_mode: host
    restart: "no"
    environment:
      PMP_LISTEN: 127.0.0.1:55052
      PMP_METRICS_LISTEN: 127.0.0.1:59102
      PMP_REPLAY_ADDR: https://127.0.0.1:55051
      PMP_LOG: info
      PMP_EXPECTED_ACTORS: "2"
      # the first update early; the test queries a checkpoint within seconds
      PMP_MIN_REPLAY: "500"
      PMP_CHECKPOINT_EVERY: "500"
      # a phase that outlasts the test: the actors exit once the curriculum is done, and the
      # test checks services that run
      PMP_UPDATES_PER_PHASE: "10000000"

  actor:
    image: localhost/pmp-drl:test
    network_mode: host
    restart: "no"
    environment:
      <<: *test-actor-env
      PMP_ACTOR_ID: test-actor-1
      PMP_SEED: "1"
      PMP_METRICS_LISTEN: 127.0.0.1:59103

  actor-2:
    image: localhost/pmp-drl:test
    command: ["actor"]
    network_mode: host
    restart: "no"
    stop_grace_period: 30s
    environment:
      <<: *test-actor-env
      PMP_ACTOR_ID: test-actor-2
      PMP_SEED: "2"
      PMP_METRICS_LISTEN: 127.0.0.1:59104
    # the token and the CA made by the servers (compose.yaml's `auth` and `tls` volumes)
    volumes:
      - auth:/var/lib/pmp/auth:ro
      - tls:/var/lib/pmp/tls:ro
    depends_on:
      replay:
        condition: service_healthy
      learner:
        condition: service_healthy
    cpus: 0.75
