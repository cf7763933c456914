# PMP-DRL service image: `pmp` (replay, learner, actor, health, status, checkpoints, ...) and
# its sibling `pmp-torch`, with the few libtorch libraries it links and the real NGSIM excerpt.
#
# Build from the repository root (the context must be the root: see /.dockerignore):
#   docker build -f deploy/Dockerfile -t pmp-drl .
#
# Build arguments:
#   BUILDER_IMAGE  Rust toolchain image of the source stage   (default rust:1.95-bookworm)
#   BASE_IMAGE     runtime base, Debian bookworm or compatible (default debian:bookworm-slim)
#   BINARIES       where the binaries come from:
#                    source    compile them here (default; downloads torch from PyPI). Pass it
#                              explicitly to podman/buildah 4.x (`--build-arg BINARIES=source`):
#                              they skip a stage named only by an ARG's default as unused.
#                    prebuilt  take them from deploy/prebuilt/ in the context, laid out by
#                              `deploy/collect-binaries.sh target/release deploy/prebuilt`
#                              (scripts/compose-test.sh does this; no toolchain needed)
#   TORCH_VERSION  the PyPI torch of the source stage; must be the Makefile's TORCH_VERSION
#   PMP_UID        uid/gid of the unprivileged user the services run as (default 10001)

ARG BUILDER_IMAGE=rust:1.95-bookworm
ARG BASE_IMAGE=debian:bookworm-slim
ARG BINARIES=source

# ---------------------------------------------------------------------------------------------
# source: compile in a Rust image against PyPI's torch wheel, as `make release` does.
FROM ${BUILDER_IMAGE} AS source
ARG TORCH_VERSION=2.13.0
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# The wheel (~4.8 GB with its CUDA dependencies) is its own layer, reused across source changes.
# .cargo/config.toml points LIBTORCH at .venv/torch (relative), a link to the wheel's package.
RUN python3 -m venv .venv \
    && .venv/bin/pip install --no-cache-dir --disable-pip-version-check "torch==${TORCH_VERSION}" \
    && ln -sfn "$(.venv/bin/python -W ignore -c 'import os, torch; print(os.path.dirname(torch.__file__))')" .venv/torch \
    && .venv/bin/python -W ignore -c "import torch; assert torch.__version__.startswith('${TORCH_VERSION}'), torch.__version__"
COPY . .
# The registry and target caches survive between builds (BuildKit and buildah both have them);
# the binaries and their libraries are collected into /out inside the same step.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --bins --locked \
    && deploy/collect-binaries.sh target/release /out

# ---------------------------------------------------------------------------------------------
# prebuilt: the same /out layout, made on the host by deploy/collect-binaries.sh.
FROM scratch AS prebuilt
COPY deploy/prebuilt/ /out/

# ---------------------------------------------------------------------------------------------
FROM ${BINARIES} AS binaries
# (a step of its own: buildah, given --layers=false, fails on a stage that merely renames another)
LABEL org.opencontainers.image.title="pmp-drl binaries"

# ---------------------------------------------------------------------------------------------
# runtime: binaries, libtorch's libraries, the data; nothing of the toolchain or the venv.
FROM ${BASE_IMAGE} AS runtime
ARG PMP_UID=10001
LABEL org.opencontainers.image.title="pmp-drl" \
      org.opencontainers.image.description="PMP-DRL distributed actor-learner services (replay, learner, actor)" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.documentation="deploy/README.md"
RUN groupadd --gid "${PMP_UID}" pmp \
    && useradd --uid "${PMP_UID}" --gid pmp --home-dir /var/lib/pmp --no-create-home \
       --shell /usr/sbin/nologin pmp \
    && mkdir -p /var/lib/pmp/replay /var/lib/pmp/learner /var/lib/pmp/auth \
    && chmod 700 /var/lib/pmp/auth \
    && chown -R pmp:pmp /var/lib/pmp
COPY --from=binaries /out/lib/ /opt/pmp/lib/
COPY --from=binaries /out/bin/ /usr/local/bin/
# The real NGSIM US-101 excerpt with its README (provenance and the FHWA attribution).
COPY data/ngsim/ /opt/pmp/data/ngsim/
ENV LD_LIBRARY_PATH=/opt/pmp/lib \
    PMP_DATA=/opt/pmp/data/ngsim/us101-0750-0805-subset.csv.gz \
    PMP_LOG=info \
    NO_COLOR=1
USER pmp
WORKDIR /var/lib/pmp
# replay gRPC, learner gRPC, replay / learner / actor metrics (Prometheus text at /metrics)
EXPOSE 50051 50052 9101 9102 9103
# Smoke check that the dynamic libraries resolve: `docker run --rm --entrypoint pmp-torch IMAGE --help`.
ENTRYPOINT ["pmp"]
CMD ["--help"]
