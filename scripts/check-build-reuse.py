#!/usr/bin/env python3
"""Checks that `make test` reuses what `make run` built.

`make run` builds the binaries (`cargo build --release --bins`); `make test` then builds the test
targets. When a dev-dependency switches on a feature of a crate the binaries also use (criterion
turning on serde's `alloc`, say), cargo compiles that crate, and everything above it, a second
time with the other features: the whole workspace twice. The root Cargo.toml pins those features
for the binaries' build too. This script asks cargo for the artifacts of both builds (both are
fresh when `make test` runs it after both builds, so it takes a second) and fails, naming the
crates and their features, when a library the binaries link is not the one the test build
links. `CARGO` names the cargo to run (default: `cargo` on the PATH).

    scripts/check-build-reuse.py [--profile release]
"""

import argparse
import json
import os
import subprocess
import sys


def artifacts(args):
    """Library artifacts (no test harnesses) of one cargo run: {filename: (crate, features)}."""
    cargo = os.environ.get("CARGO", "cargo")
    cmd = [cargo, *args, "--message-format=json-render-diagnostics"]
    # cargo's progress and diagnostics go to the terminal; the JSON messages come back here.
    run = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if run.returncode != 0:
        sys.exit(f"check-build-reuse: `{' '.join(cmd)}` failed with status {run.returncode}")
    found = {}
    for line in run.stdout.splitlines():
        if not line.startswith("{"):
            continue
        msg = json.loads(line)
        if msg.get("reason") != "compiler-artifact" or msg["profile"]["test"]:
            continue
        kinds = set(msg["target"]["kind"])
        if not kinds & {"lib", "rlib", "proc-macro"}:
            continue
        for name in msg["filenames"]:
            if name.endswith((".rlib", ".so")):
                found[name] = (msg["target"]["name"], msg["features"])
    return found


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="release", help="cargo profile of both builds")
    opts = parser.parse_args()
    profile = ["--profile", opts.profile]
    bins = artifacts(["build", *profile, "--bins"])
    tests = artifacts(["test", *profile, "--workspace", "--no-run"])
    if not bins:
        sys.exit("check-build-reuse: the binaries' build reported no library artifacts")
    missing = sorted((crate, features, name) for name, (crate, features) in bins.items() if name not in tests)
    if missing:
        print(
            f"check-build-reuse: {len(missing)} of the {len(bins)} libraries the binaries link are "
            "built again, with other features, for the tests:",
            file=sys.stderr,
        )
        for crate, features, name in missing:
            print(f"  {crate} {features}  ({os.path.basename(name)})", file=sys.stderr)
        print(
            "Pin the features the tests switch on in the root Cargo.toml's [dependencies].",
            file=sys.stderr,
        )
        sys.exit(1)
    print(f"check-build-reuse: the test build reuses all {len(bins)} libraries of the binaries' build")


if __name__ == "__main__":
    main()
