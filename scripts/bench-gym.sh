#!/usr/bin/env bash
# pmp/NGSIM-v0 against highway-env through Gymnasium's API (scripts/bench_gym.py), in
# .venv-gym-bench (highway-env, pygame-ce and this project's wheel; set up on first use).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-gym-bench
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
make python
"$VENV/bin/pip" install --quiet --disable-pip-version-check highway-env==1.12.2 gymnasium==1.4.0
"$VENV/bin/pip" install --quiet --disable-pip-version-check --force-reinstall --no-deps target/wheels/pmp_gym-0.1.0-*.whl
"$VENV/bin/python" scripts/bench_gym.py "$@"
