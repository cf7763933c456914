# PMP-DRL build entry points. `make run` and `make test` install what they need on first use:
# a project-local Python virtual environment with PyPI's torch 2.13.0 (the libtorch that
# tch 0.26 links against). protoc comes from the protoc-bin-vendored crate.

SHELL := /bin/bash
PYTHON ?= python3
VENV := $(CURDIR)/.venv
TORCH_VERSION := 2.13.0
VENV_STAMP := $(VENV)/.pmp-torch-$(TORCH_VERSION)
PY_PACKAGES := torch==$(TORCH_VERSION) numpy pandas safetensors
# --no-compile: no byte-compiling of every module at install time (torch alone has thousands;
# 80 s -> 61 s for the first venv here); Python compiles what it imports on first import.
PIP_INSTALL = $(VENV)/bin/pip install --quiet --disable-pip-version-check --no-compile
# Python gRPC tools: the test suite's grpcio client (scripts/pmp_client.py) generates its stubs
# from proto/ with grpc_tools.protoc.
GRPC_VERSION := 1.85.1
GRPC_PACKAGES := grpcio==$(GRPC_VERSION) grpcio-tools==$(GRPC_VERSION) grpcio-health-checking==$(GRPC_VERSION) grpcio-reflection==$(GRPC_VERSION) protobuf==7.37.0
GRPC_STAMP := $(VENV)/.pmp-grpc-$(GRPC_VERSION)
# TensorBoard's own reader checks the learner's event files in the test suite.
TENSORBOARD_VERSION := 2.22.0
TENSORBOARD_STAMP := $(VENV)/.pmp-tensorboard-$(TENSORBOARD_VERSION)
# Validators of deploy/ used by the test suite (tests/tests/deploy.rs): Debian's docker-compose
# (v1; `config` needs no engine) and PyPI's kubernetes-validate in the venv.
K8S_VALIDATE_VERSION := 1.37.0
K8S_VALIDATE_STAMP := $(VENV)/.pmp-kubernetes-validate-$(K8S_VALIDATE_VERSION)
# The Gymnasium environment (python/): built by maturin into a wheel, installed in the venv
# with Gymnasium and, for its test, Stable-Baselines3.
MATURIN_VERSION := 1.16.0
GYM_PACKAGES := maturin==$(MATURIN_VERSION) gymnasium==1.4.0 stable-baselines3==2.9.2
GYM_STAMP := $(VENV)/.pmp-gym-tools-$(MATURIN_VERSION)
# twine's `check` of the wheel's and the source distribution's metadata (what PyPI renders).
TWINE_VERSION := 7.0.0
TWINE_STAMP := $(VENV)/.pmp-twine-$(TWINE_VERSION)
# A virtual environment with nothing of the project's in it, for the source distribution.
SDIST_VENV := target/sdist-venv

# .cargo/config.toml points tch at .venv/torch (a link to the wheel's package directory);
# build.rs files embed its lib directory as an rpath, so nothing needs LD_LIBRARY_PATH.
export PATH := $(VENV)/bin:$(PATH)
export CARGO_TERM_COLOR ?= never

CARGO ?= cargo
RUN_DIR ?= runs/default

REPRODUCE_DIR ?= runs/reproduce

.PHONY: fuzz python python-data python-sdist test-python test-python-sdist bench-gym all build release run reproduce test test-dev test-faults test-fast bench bench-criterion bench-parse fmt clippy clean venv deploy-tools test-compose bench-replay bench-loop bench-wal bench-pinned

all: build

venv: $(VENV_STAMP)

$(VENV_STAMP):
	@echo "==> setting up $(VENV) with torch $(TORCH_VERSION) (first use only)"
	$(PYTHON) -m venv $(VENV)
	$(PIP_INSTALL) $(PY_PACKAGES)
	$(VENV)/bin/python -c "import torch; assert torch.__version__.startswith('$(TORCH_VERSION)'), torch.__version__"
	ln -sfn "$$($(VENV)/bin/python -c 'import torch, os; print(os.path.dirname(torch.__file__))')" $(VENV)/torch
	@touch $@

# Installed on first use; `make deploy-tools` again after removing either.
deploy-tools: /usr/bin/docker-compose $(K8S_VALIDATE_STAMP)

/usr/bin/docker-compose:
	@echo "==> installing docker-compose (Debian package, first use only)"
	apt-get update -qq
	DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose

# The partition test (tests/tests/services/partition.rs) cuts a network namespace off with
# iptables (Debian's package; docker-compose's recommended docker.io brings it too, but the
# test should not rest on a recommendation).
/usr/sbin/iptables:
	@echo "==> installing iptables (Debian package, first use only)"
	apt-get update -qq
	DEBIAN_FRONTEND=noninteractive apt-get install -y -qq iptables

$(K8S_VALIDATE_STAMP): $(VENV_STAMP)
	@echo "==> installing kubernetes-validate $(K8S_VALIDATE_VERSION) into $(VENV) (first use only)"
	$(PIP_INSTALL) kubernetes-validate==$(K8S_VALIDATE_VERSION)
	@touch $@

$(TENSORBOARD_STAMP): $(VENV_STAMP)
	@echo "==> installing tensorboard $(TENSORBOARD_VERSION) into $(VENV) (first use only)"
	$(PIP_INSTALL) tensorboard==$(TENSORBOARD_VERSION)
	@touch $@

$(GYM_STAMP): $(VENV_STAMP)
	@echo "==> installing maturin, gymnasium and stable-baselines3 into $(VENV) (first use only)"
	$(PIP_INSTALL) $(GYM_PACKAGES)
	@touch $@

$(TWINE_STAMP): $(VENV_STAMP)
	@echo "==> installing twine $(TWINE_VERSION) into $(VENV) (first use only)"
	$(PIP_INSTALL) twine==$(TWINE_VERSION)
	@touch $@

# The shipped NGSIM excerpt and its README inside the Python package's source tree.
python-data:
	mkdir -p python/py/pmp_gym/data
	cp data/ngsim/*.csv.gz data/ngsim/README.md python/py/pmp_gym/data/

# The wheel of the Gymnasium environment (pmp_gym, the Rust simulator through pyo3), with the
# shipped NGSIM excerpt inside, built into target/wheels and installed in the venv.
python: $(GYM_STAMP) python-data
	cd python && CARGO_TARGET_DIR=$(CURDIR)/target/python PATH=$(VENV)/bin:$$PATH \
		$(VENV)/bin/maturin build --release --quiet --out $(CURDIR)/target/wheels
	$(PIP_INSTALL) --force-reinstall --no-deps target/wheels/pmp_gym-0.1.0-*.whl

# The source distribution (target/wheels/pmp_gym-0.1.0.tar.gz: the extension's crate, the
# pmp-common crate it builds on, the Python package and the excerpt), for platforms without a
# wheel; `pip install` of it compiles the extension with the Rust toolchain on the PATH.
python-sdist: $(GYM_STAMP) python-data
	cd python && CARGO_TARGET_DIR=$(CURDIR)/target/python $(VENV)/bin/maturin sdist --out $(CURDIR)/target/wheels

# The package as a user meets it: twine's check of both distributions' metadata, the source
# distribution installed with pip into a new venv (PyPI's gymnasium and numpy, the extension
# compiled from the sdist's sources; the registry crates it locks come from the wheel's cargo
# cache, target/python) and checked there from outside the repository (python/tests/
# installed_check.py: metadata, the excerpt and its attribution inside the package, Gymnasium's
# checker, a fixed rollout), then the same rollout with the wheel in the project's venv, which
# must give the same digest.
test-python-sdist: python python-sdist $(TWINE_STAMP)
	$(VENV)/bin/twine check --strict target/wheels/pmp_gym-0.1.0.tar.gz target/wheels/pmp_gym-0.1.0-*.whl
	rm -rf $(SDIST_VENV)
	$(PYTHON) -m venv $(SDIST_VENV)
	CARGO_TARGET_DIR=$(CURDIR)/target/python \
		$(SDIST_VENV)/bin/pip install --quiet --disable-pip-version-check --no-compile target/wheels/pmp_gym-0.1.0.tar.gz
	$(SDIST_VENV)/bin/pip check
	cd /tmp && $(CURDIR)/$(SDIST_VENV)/bin/python -W ignore $(CURDIR)/python/tests/installed_check.py \
		--not-under $(CURDIR)/python --write $(CURDIR)/$(SDIST_VENV)/rollout.json
	cd /tmp && $(VENV)/bin/python -W ignore $(CURDIR)/python/tests/installed_check.py \
		--not-under $(CURDIR)/python --compare $(CURDIR)/$(SDIST_VENV)/rollout.json

# The Gymnasium environment's tests (python/tests): Gymnasium's checker, seeding, truncation,
# bad input, vectorised use, Stable-Baselines3's DQN end to end.
test-python: python release
	$(VENV)/bin/python -m unittest discover -s python/tests -v

# pmp/NGSIM-v0 against highway-env through Gymnasium (its own venv, set up on first use).
bench-gym: python
	scripts/bench-gym.sh

$(GRPC_STAMP): $(VENV_STAMP)
	@echo "==> installing the Python gRPC tools into $(VENV) (first use only)"
	$(PIP_INSTALL) $(GRPC_PACKAGES)
	@touch $@

build: $(VENV_STAMP)
	$(CARGO) build --workspace --bins

release: $(VENV_STAMP)
	$(CARGO) build --release --bins

# The main job on the embedded default data: data, labels and baselines (demo), the learning
# pipeline in one process (MNN predictor -> imitation network -> DDQN -> evaluation), then the
# distributed system on this machine (replay, learner and two actors as processes) training a
# DDQN on the pipeline's predictor and frozen imitation encoder.
run: release
	./target/release/pmp demo --out $(RUN_DIR)
	./target/release/pmp pipeline --out $(RUN_DIR)
	./target/release/pmp local --out $(RUN_DIR)/local --predictor $(RUN_DIR)/predictor --imitation $(RUN_DIR)/imitation

# The paper's whole study on the embedded synthetic default (about 50 minutes on 2 cores, 5 seeds
# and 2 of the paper's set-up),
# then its report, JSON and figures copied to docs/reproduce (the checked-in example).
reproduce: release
	./target/release/pmp reproduce --out $(REPRODUCE_DIR)
	mkdir -p docs/reproduce/figures
	cp $(REPRODUCE_DIR)/report.md $(REPRODUCE_DIR)/report.html $(REPRODUCE_DIR)/report.json docs/reproduce/
	cp $(REPRODUCE_DIR)/figures/*.png $(REPRODUCE_DIR)/figures/*.svg docs/reproduce/figures/

# The whole test suite, then every criterion benchmark once in its test mode (a bench that no
# longer runs fails here, not when someone measures). It runs in the release profile, the one
# `make run` and `make test-compose` build: one build of the dependencies serves all three,
# and the learning and service tests run at full speed; scripts/check-build-reuse.py fails the
# run when the test targets would compile a dependency or workspace library a second time.
# `make test-dev` runs the same suite in the dev profile (debug assertions and overflow checks
# on, incremental rebuilds).
TEST_PROFILE ?= --release

test: $(VENV_STAMP) $(GRPC_STAMP) $(TENSORBOARD_STAMP) deploy-tools /usr/sbin/iptables
	$(CARGO) build $(TEST_PROFILE) --workspace --bins
	$(CARGO) test $(TEST_PROFILE) --workspace --no-run
	$(if $(TEST_PROFILE),CARGO="$(CARGO)" $(VENV)/bin/python scripts/check-build-reuse.py)
	$(CARGO) test $(TEST_PROFILE) --workspace --no-fail-fast
	$(CARGO) test $(TEST_PROFILE) --workspace --bench '*'
	$(MAKE) test-python test-python-sdist

test-dev:
	$(MAKE) test TEST_PROFILE=

# The fault and load tests alone (real processes killed, stopped, fed bad input; part of
# `make test` too): tests/tests/services.rs.
test-faults: $(VENV_STAMP) $(GRPC_STAMP) /usr/sbin/iptables
	$(CARGO) build $(TEST_PROFILE) --workspace --bins
	$(CARGO) test $(TEST_PROFILE) -p pmp-tests --test tests -- services::

# Coverage-guided fuzzing (cargo-fuzz, libFuzzer; needs a nightly toolchain, installs
# cargo-fuzz on first use) of the readers of untrusted bytes, FUZZ_SECONDS per target
# (default 60); the seed corpora come from the stable harnesses (scripts/fuzz.sh).
fuzz: $(VENV_STAMP)
	scripts/fuzz.sh

# compose.yaml run for real under podman: image, replay, learner, two actors
# (installs podman, runc, debootstrap and podman-compose on first use; needs root for apt).
test-compose: $(VENV_STAMP)
	scripts/compose-test.sh

# One benchmark table: criterion micro benchmarks, scripted end-to-end runs and their peers
# (PyTorch, pandas, Reverb) side by side, with targets: bench-data/table/table.md
# (docs/performance.md). QUICK=1 for short runs, SKIP_REPLAY=1 without Reverb.
bench: release
	scripts/bench-table.sh

# Every criterion benchmark at its full settings, without the table.
bench-criterion: $(VENV_STAMP)
	$(CARGO) bench -p pmp-common
	$(CARGO) bench -p pmp-model
	$(CARGO) bench -p pmp-replay

# Parse + index of a full-density 15-minute window against pandas.read_csv, whole process.
bench-parse: release
	scripts/bench-parse.sh

fmt:
	$(CARGO) fmt --all

clippy: $(VENV_STAMP)
	$(CARGO) clippy --workspace --all-targets

clean:
	$(CARGO) clean

# Replay service against DeepMind Reverb (PyPI dm-reverb in .venv-reverb, set up on first use):
# same item size and client count, loopback, inserts/s and samples/s side by side with ratios.
bench-replay: release
	scripts/bench-replay.sh

# Insert throughput of the replay under each durability setting of its log (off, write, fsync).
bench-wal: release
	scripts/bench-wal.sh

# The whole distributed loop (pmp local: replay, learner, two actors) on 2 cores: env steps/s
# collected and updates/s learned together, medians of 3 runs, limiter on and off.
bench-loop: release
	scripts/bench-loop.sh

# The N-machine model checked on one machine: pmp local with the actors pinned to core 0 and the
# learner and replay to core 1 (taskset), 1 and 2 actor processes (docs/performance.md).
bench-pinned: release
	scripts/bench-pinned.sh
