#!/usr/bin/env bash
# The real compose run (`make test-compose`): compose.yaml (the repository root's) with the override
# deploy/compose.test.yml under podman, with two actors, on this machine's loopback.
#
#  1. installs what is missing: podman, runc, debootstrap, curl (apt; needs root) and
#     podman-compose (PyPI, pinned, into the project's .venv);
#  2. builds the release binaries (`make release`); meanwhile makes a Debian bookworm base
#     image with debootstrap and `podman import` (once; kept as localhost/pmp-base:bookworm);
#  3. builds the image from deploy/Dockerfile with BINARIES=prebuilt (binaries and libtorch's
#     libraries collected into deploy/prebuilt/), checks that `pmp` and `pmp-torch` start in it;
#  4. `podman-compose up -d`, then waits, with a deadline, until the learner's weights version
#     advances, both actors report env steps and the replay holds items; queries a checkpoint
#     (`pmp checkpoints list`, then `act`) over TLS with the CA the servers made on the tls
#     volume and the reader token they made on the auth volume, after checking that plain
#     text, a client without the CA and a call without the token are refused; stops the services (SIGTERM) and checks that each
#     exited within its grace period;
#  5. always removes the containers and volumes; on failure prints the containers' logs.
#
# Environment: PMP_COMPOSE_TEST_TIMEOUT (seconds to wait for training progress, default 600),
# PMP_COMPOSE_TEST_KEEP=1 (leave the services running), PMP_COMPOSE_TEST_SKIP_BUILD=1 (use the
# binaries in target/release as they are), DEBIAN_MIRROR (for debootstrap).
#
# Podman runs with its own containers.conf (CONTAINERS_CONF): no default ulimits (raising
# RLIMIT_NOFILE is refused in this sandbox) and runc (crun refuses the hybrid cgroup layout).
# Everything listens on 127.0.0.1 (host networking), ports 55051/55052 and 59101-59104.
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

IMAGE=localhost/pmp-drl:test
BASE_IMAGE=localhost/pmp-base:bookworm
PROJECT=pmp-test
PODMAN_COMPOSE_VERSION=1.0.6
TIMEOUT=${PMP_COMPOSE_TEST_TIMEOUT:-600}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
MAKE=${MAKE:-make}

REPLAY=https://127.0.0.1:55051
LEARNER=https://127.0.0.1:55052
REPLAY_METRICS=http://127.0.0.1:59101/metrics
LEARNER_METRICS=http://127.0.0.1:59102/metrics
ACTOR_METRICS=(http://127.0.0.1:59103/metrics http://127.0.0.1:59104/metrics)
PORTS=(55051 55052 59101 59102 59103 59104)

work=$root/target/compose-test
mkdir -p "$work"
PMP=$root/target/release/pmp
PODMAN_COMPOSE=$root/.venv/bin/podman-compose
COMPOSE_FILES=(-f compose.yaml -f deploy/compose.test.yml)

t0=$SECONDS
step_name=
step_start=
timings=()
step() {
    end_step
    step_name=$1
    step_start=$SECONDS
    printf '\n==> [%4ds] %s\n' $((SECONDS - t0)) "$1"
}
end_step() {
    if [[ -n $step_name ]]; then
        timings+=("$(printf '%5ds  %s' $((SECONDS - step_start)) "$step_name")")
    fi
    step_name=
}
fail() {
    echo "compose-test: FAILED: $*" >&2
    exit 1
}

compose() {
    "$PODMAN_COMPOSE" -p "$PROJECT" "${COMPOSE_FILES[@]}" "$@"
}
project_containers() {
    podman ps -a -q --filter "label=io.podman.compose.project=$PROJECT"
}
remove_project() {
    local ids vols
    ids=$(project_containers 2>/dev/null || true)
    if [[ -n $ids ]]; then
        # shellcheck disable=SC2086
        podman rm -f -t 10 $ids >/dev/null 2>&1 || true
    fi
    vols=$(podman volume ls -q --filter "label=io.podman.compose.project=$PROJECT" 2>/dev/null || true)
    if [[ -n $vols ]]; then
        # shellcheck disable=SC2086
        podman volume rm -f $vols >/dev/null 2>&1 || true
    fi
}
print_logs() {
    local name
    for name in $(podman ps -a --filter "label=io.podman.compose.project=$PROJECT" --format '{{.Names}}' 2>/dev/null); do
        echo "----- logs of $name ($(podman inspect --format '{{.State.Status}} exit={{.State.ExitCode}}' "$name" 2>/dev/null)) -----"
        podman logs --tail 200 "$name" 2>&1 || true
    done
}

started=0
on_exit() {
    local rc=$?
    end_step
    if ((started)); then
        if ((rc != 0)); then
            echo "compose-test: failed (exit $rc); the containers' logs follow" >&2
            print_logs >&2
        fi
        if [[ ${PMP_COMPOSE_TEST_KEEP:-0} == 1 ]]; then
            echo "PMP_COMPOSE_TEST_KEEP=1: services left running; remove with: CONTAINERS_CONF=$CONTAINERS_CONF $PODMAN_COMPOSE -p $PROJECT ${COMPOSE_FILES[*]} down -v"
        else
            remove_project
        fi
    fi
    if [[ -n ${debootstrap_pid:-} ]]; then
        kill "$debootstrap_pid" 2>/dev/null || true
    fi
    echo
    echo "compose-test timings:"
    printf '  %s\n' "${timings[@]}"
    printf '  %5ds  total\n' $((SECONDS - t0))
    # The plain closing line CI reads, after cargo test's.
    if ((rc == 0)); then
        echo "compose: 1 passed, 0 failed"
    else
        echo "compose: 0 passed, 1 failed"
    fi
    exit $rc
}
trap on_exit EXIT
trap 'exit 130' INT TERM

# --- 1. tools -------------------------------------------------------------------------------
step "tools"
missing=()
command -v podman >/dev/null || missing+=(podman)
[[ -x /usr/sbin/runc || -x /usr/bin/runc ]] || missing+=(runc)
command -v debootstrap >/dev/null || [[ -x /usr/sbin/debootstrap ]] || missing+=(debootstrap)
command -v curl >/dev/null || missing+=(curl)
if ((${#missing[@]})); then
    if ((EUID != 0)); then
        fail "missing ${missing[*]}; install them (apt-get install ${missing[*]}) or run as root"
    fi
    echo "installing ${missing[*]} (apt)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
export PATH=$PATH:/usr/sbin:/sbin
podman --version

export CONTAINERS_CONF=$work/containers.conf
cat >"$CONTAINERS_CONF" <<'EOF'
# scripts/compose-test.sh: podman's default ulimits are refused here, crun refuses hybrid cgroups.
[containers]
default_ulimits = []

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF

for p in "${PORTS[@]}"; do
    if (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then
        fail "port $p on 127.0.0.1 is in use; the test needs ${PORTS[*]}"
    fi
done
# Leftovers of an interrupted run.
remove_project

# --- 2. binaries, and the base image in the background ---------------------------------------
debootstrap_pid=
if podman image exists "$BASE_IMAGE"; then
    echo "base image $BASE_IMAGE exists"
else
    rootfs=$work/rootfs
    rm -rf "$rootfs"
    echo "debootstrap bookworm (minbase) from $MIRROR in the background, log: $work/debootstrap.log"
    # The runtime needs only what minbase has: libc, libstdc++, libgcc_s, passwd (useradd);
    # libgomp comes from the torch wheel with the other libtorch libraries.
    debootstrap --variant=minbase bookworm "$rootfs" "$MIRROR" >"$work/debootstrap.log" 2>&1 &
    debootstrap_pid=$!
fi

step "make release"
if [[ ${PMP_COMPOSE_TEST_SKIP_BUILD:-0} == 1 && -x $PMP && -x $root/target/release/pmp-torch ]]; then
    echo "PMP_COMPOSE_TEST_SKIP_BUILD=1: using the binaries in target/release as they are"
else
    "$MAKE" --no-print-directory release
fi

step "podman-compose $PODMAN_COMPOSE_VERSION"
if [[ $("$root/.venv/bin/python" -c 'import importlib.metadata as m; print(m.version("podman-compose"))' 2>/dev/null) != "$PODMAN_COMPOSE_VERSION" ]]; then
    # 1.0.6 and not Debian's 1.0.3, which adds a network to host-networked containers.
    "$root/.venv/bin/pip" install --quiet --disable-pip-version-check "podman-compose==$PODMAN_COMPOSE_VERSION"
fi
"$PODMAN_COMPOSE" version 2>/dev/null | grep -m 1 'podman-compose version' || true

if [[ -n $debootstrap_pid ]]; then
    step "debootstrap + podman import"
    if ! wait "$debootstrap_pid"; then
        debootstrap_pid=
        tail -n 30 "$work/debootstrap.log" >&2
        fail "debootstrap failed (log: $work/debootstrap.log)"
    fi
    debootstrap_pid=
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    tar -C "$rootfs" -c . | podman import --message "debootstrap --variant=minbase bookworm" - "$BASE_IMAGE" >/dev/null
    rm -rf "$rootfs"
    podman image ls "$BASE_IMAGE"
fi

# --- 3. image --------------------------------------------------------------------------------
step "podman build (BINARIES=prebuilt)"
deploy/collect-binaries.sh target/release deploy/prebuilt
old_image=$(podman image inspect --format '{{.Id}}' "$IMAGE" 2>/dev/null || true)
podman build --quiet --pull=never --layers=false -f deploy/Dockerfile \
    --build-arg BASE_IMAGE="$BASE_IMAGE" --build-arg BINARIES=prebuilt -t "$IMAGE" . >/dev/null
rm -rf deploy/prebuilt
new_image=$(podman image inspect --format '{{.Id}}' "$IMAGE")
if [[ -n $old_image && $old_image != "$new_image" ]]; then
    podman rmi "$old_image" >/dev/null 2>&1 || true
fi
podman image ls "$IMAGE"

step "smoke runs in the image"
podman run --rm --network none "$IMAGE" --version
podman run --rm --network none "$IMAGE" --help >/dev/null
podman run --rm --network none --entrypoint pmp-torch "$IMAGE" --help >/dev/null
podman run --rm --network none "$IMAGE" doctor
inspect=$(podman run --rm --network none "$IMAGE" data inspect /opt/pmp/data/ngsim/us101-0750-0805-subset.csv.gz)
head -n 3 <<<"$inspect"

# --- 4. the services -------------------------------------------------------------------------
step "podman-compose up"
started=1
# The services by name: podman-compose 1.0.6 does not know compose profiles, so naming them
# leaves the `monitoring` profile's Prometheus and Grafana (Docker Hub images) out.
compose up -d --no-build replay learner actor actor-2 >"$work/up.log" 2>&1 || {
    cat "$work/up.log" >&2
    fail "podman-compose up failed"
}
podman ps -a --filter "label=io.podman.compose.project=$PROJECT" --format '{{.Names}}  {{.Status}}'
n=$(project_containers | wc -l)
((n == 4)) || fail "expected 4 containers (replay, learner, 2 actors), found $n"

# The sum of a Prometheus metric's samples (all label sets) at URL, or empty.
metric() {
    curl -fsS --max-time 3 "$1" 2>/dev/null |
        awk -v m="$2" '$1 == m || index($1, m "{") == 1 { s += $NF; n++ } END { if (n) printf "%.0f", s }'
}
# Fields of `pmp status --json`: "weights_version updates env_steps actors".
status_fields() {
    "$PMP" status --learner "$LEARNER" --json 2>/dev/null | python3 -c '
import json, sys
s = json.load(sys.stdin)
a = s.get("actors")
n = len(a) if isinstance(a, (list, dict)) else (a or 0)
print(int(s.get("weights_version") or 0), int(s.get("updates") or 0), int(s.get("env_steps") or 0), int(n))
'
}
all_running() {
    local name state
    for name in $(podman ps -a --filter "label=io.podman.compose.project=$PROJECT" --format '{{.Names}}'); do
        state=$(podman inspect --format '{{.State.Status}}' "$name")
        if [[ $state != running ]]; then
            echo "container $name is $state (exit $(podman inspect --format '{{.State.ExitCode}}' "$name"))" >&2
            return 1
        fi
    done
}

step "servers healthy (TLS)"
deadline=$((SECONDS + 120))
# The servers made a development CA on the tls volume (--tls-init); a client outside takes
# it from there, as the README says.
until podman exec "${PROJECT}_replay_1" cat /var/lib/pmp/tls/ca.pem >"$work/ca.pem" 2>/dev/null &&
    [[ -s $work/ca.pem ]]; do
    all_running || fail "a service stopped before it made its certificates"
    ((SECONDS < deadline)) || fail "no CA on the tls volume within 120 s"
    sleep 1
done
export PMP_TLS_CA=$work/ca.pem
until "$PMP" health "$REPLAY" >/dev/null 2>&1 && "$PMP" health "$LEARNER" >/dev/null 2>&1; do
    all_running || fail "a service stopped before it was healthy"
    ((SECONDS < deadline)) || fail "replay and learner not SERVING within 120 s"
    sleep 2
done
# The compose healthchecks themselves (podman runs them on demand here: no systemd timers).
for svc in replay learner; do
    podman healthcheck run "${PROJECT}_${svc}_1" >/dev/null ||
        fail "the healthcheck of $svc in compose.yaml does not pass"
done
# TLS only: plain text gets no answer, and a client that does not know the CA refuses them.
for addr in "$REPLAY" "$LEARNER"; do
    if "$PMP" health "${addr/https:/http:}" >/dev/null 2>&1; then
        fail "$addr answered plain text"
    fi
    if env -u PMP_TLS_CA "$PMP" health "$addr" >"$work/untrusted.log" 2>&1; then
        fail "a client without the CA trusted $addr"
    fi
    grep -q "UnknownIssuer\|certificate" "$work/untrusted.log" ||
        fail "a client without the CA failed for another reason: $(cat "$work/untrusted.log")"
done
echo "replay and learner SERVING over TLS only; compose healthchecks pass"

step "tokens"
# The servers made a token table on the auth volume; a client outside reads its token there.
podman exec "${PROJECT}_learner_1" cat /var/lib/pmp/auth/reader.token >"$work/reader.token" ||
    fail "no reader token on the auth volume"
chmod 600 "$work/reader.token"
if "$PMP" status --learner "$LEARNER" >"$work/no-token.log" 2>&1; then
    fail "the learner answered Status without a token"
fi
grep -q "Unauthenticated\|UNAUTHENTICATED\|needs .authorization" "$work/no-token.log" ||
    fail "Status without a token was refused for another reason: $(cat "$work/no-token.log")"
export PMP_TOKEN_FILE=$work/reader.token
"$PMP" status --learner "$LEARNER" >/dev/null || fail "Status with the reader token failed"
echo "calls without a token are refused (UNAUTHENTICATED); the reader token from the volume works"

step "training progress (deadline ${TIMEOUT}s)"
deadline=$((SECONDS + TIMEOUT))
first_version=
while :; do
    all_running || fail "a service stopped while training"
    read -r version updates env_steps actors < <(status_fields || echo "- - - -")
    replay_size=$(metric "$REPLAY_METRICS" pmp_replay_size)
    learner_version=$(metric "$LEARNER_METRICS" pmp_learner_weights_version)
    a1=$(metric "${ACTOR_METRICS[0]}" pmp_actor_env_steps_total)
    a2=$(metric "${ACTOR_METRICS[1]}" pmp_actor_env_steps_total)
    printf '  [%4ds] weights_version=%s updates=%s env_steps=%s actors=%s | replay_size=%s learner_weights_version=%s actor_env_steps=%s,%s\n' \
        $((SECONDS - t0)) "$version" "$updates" "$env_steps" "$actors" "${replay_size:--}" "${learner_version:--}" "${a1:--}" "${a2:--}"
    if [[ $version =~ ^[0-9]+$ && -z $first_version ]]; then
        first_version=$version
    fi
    if [[ $version =~ ^[0-9]+$ ]] && ((version > first_version && version >= 1)) &&
        ((env_steps > 0 && actors >= 2)) &&
        [[ ${replay_size:-0} -gt 0 && ${learner_version:-0} -ge 1 && ${a1:-0} -gt 0 && ${a2:-0} -gt 0 ]]; then
        echo "learner weights advanced from version $first_version to $version; both actors step; replay holds $replay_size items"
        break
    fi
    ((SECONDS < deadline)) || fail "no training progress within ${TIMEOUT}s (see the last line above)"
    sleep 5
done

step "checkpoints"
latest_checkpoint() {
    "$PMP" checkpoints list --learner "$LEARNER" --json 2>/dev/null | python3 -c '
import json, sys
v = json.load(sys.stdin)
if isinstance(v, dict):
    v = v.get("checkpoints", [])
names = [c if isinstance(c, str) else (c.get("name") or c.get("id")) for c in v]
names = [n for n in names if n]
print(names[-1] if names else "")
'
}
deadline=$((SECONDS + 300))
checkpoint=
until checkpoint=$(latest_checkpoint) && [[ -n $checkpoint ]]; do
    all_running || fail "a service stopped while waiting for a checkpoint"
    ((SECONDS < deadline)) || fail "the learner listed no checkpoint within 300 s"
    sleep 5
done
"$PMP" checkpoints list --learner "$LEARNER"
# The learner keeps only its latest checkpoints, and it writes them fast here: a listed one
# may be gone by the time it is asked for, so ask for the newest, a few times.
acted=0
for attempt in 1 2 3 4 5; do
    checkpoint=$(latest_checkpoint)
    echo "act under checkpoint $checkpoint (attempt $attempt):"
    if "$PMP" checkpoints act "$checkpoint" --learner "$LEARNER"; then
        acted=1
        break
    fi
    sleep 1
done
((acted)) || fail "pmp checkpoints act failed 5 times"

step "graceful stop (SIGTERM)"
compose stop >"$work/stop.log" 2>&1 || {
    cat "$work/stop.log" >&2
    fail "podman-compose stop failed"
}
bad=0
for name in $(podman ps -a --filter "label=io.podman.compose.project=$PROJECT" --format '{{.Names}}'); do
    code=$(podman inspect --format '{{.State.ExitCode}}' "$name")
    echo "  $name exited with $code"
    # 137: SIGKILL after the grace period, i.e. SIGTERM did not stop it.
    if [[ $code == 137 ]]; then bad=1; fi
    # How the shutdown went (an actor's watchdog names the stage it waited in).
    podman logs --tail 400 "$name" 2>&1 | grep -E 'SIGTERM|shutdown did not finish|actor finished|stopped' | sed 's/^/      /' | cut -c1-220 || true
done
((bad == 0)) || fail "a service did not stop on SIGTERM within its grace period"
# What the volumes keep across a restart: the replay's snapshot and the learner's checkpoints.
replay_dir=$(podman volume inspect --format '{{.Mountpoint}}' "${PROJECT}_replay-data")
learner_dir=$(podman volume inspect --format '{{.Mountpoint}}' "${PROJECT}_learner-data")
[[ -s $replay_dir/snapshot ]] || fail "the replay wrote no snapshot into its volume at shutdown"
ls -l "$replay_dir"
n=$(find "$learner_dir/checkpoints" -mindepth 1 -maxdepth 1 2>/dev/null | wc -l)
((n > 0)) || fail "no checkpoint in the learner's volume"
echo "learner volume: $n checkpoints"

step "podman-compose down"
compose down -v >"$work/down.log" 2>&1 || {
    cat "$work/down.log" >&2
    fail "podman-compose down failed"
}
started=0
end_step
