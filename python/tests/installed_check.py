"""Checks an installed pmp-gym as a user of the package meets it (`make test-python-sdist`:
the source distribution built, installed into a new virtual environment and checked there,
then compared with the wheel in the project's venv).

    python installed_check.py --not-under SRC [--write DIGEST | --compare DIGEST]

It fails (exit status 1, with what and where) when the package is imported from the source tree SRC
instead of the environment's site-packages, when its metadata lacks its description, licence
or dependencies, when the NGSIM excerpt or its attribution is not inside the package, when
Gymnasium's checker rejects the environment, or when a fixed rollout differs from the one
another installation wrote (the source build must drive exactly as the wheel does).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import struct
import sys
from importlib import metadata


def fail(message: str) -> None:
    print(f"installed_check: {message}", file=sys.stderr)
    sys.exit(1)


def check_location(not_under: str) -> str:
    import pmp_gym
    import pmp_gym._pmp_gym as native

    repo = os.path.realpath(not_under)
    for module in (pmp_gym, native):
        path = os.path.realpath(module.__file__)
        if path.startswith(repo + os.sep):
            fail(f"{module.__name__} was imported from {path}, inside {repo}: not the installed package")
    return os.path.dirname(os.path.realpath(pmp_gym.__file__))


def check_metadata() -> dict:
    meta = metadata.metadata("pmp-gym")
    found = {
        "version": meta.get("Version"),
        "summary": meta.get("Summary"),
        "license": meta.get("License") or meta.get("License-Expression"),
        "requires_python": meta.get("Requires-Python"),
        "requires": sorted(metadata.requires("pmp-gym") or []),
        "description_type": meta.get("Description-Content-Type"),
    }
    for field in ("version", "summary", "license", "requires_python", "description_type"):
        if not found[field]:
            fail(f"package metadata: field {field} is missing")
    if not any(r.startswith("gymnasium") for r in found["requires"]):
        fail(f"package metadata: Requires-Dist {found['requires']} lacks gymnasium")
    # The long description is the message's body (Metadata-Version 2.1+) or, older, a field.
    body = getattr(meta, "get_payload", lambda: None)()
    description = body or meta.get("Description") or ""
    if "pmp/NGSIM-v0" not in description:
        fail("package metadata: the long description (python/README.md) is missing")
    return found


def check_data(package_dir: str) -> list:
    import pmp_gym

    files = pmp_gym.default_data()
    if not files:
        fail(f"no NGSIM excerpt in {package_dir}/data")
    for f in files:
        if not os.path.realpath(f).startswith(package_dir + os.sep):
            fail(f"the excerpt {f} is not inside the installed package {package_dir}")
    readme = os.path.join(package_dir, "data", "README.md")
    if not os.path.isfile(readme):
        fail(f"{readme}: the excerpt's README (its attribution) is not in the package")
    with open(readme, encoding="utf-8") as fh:
        if "Next Generation Simulation (NGSIM)" not in fh.read():
            fail(f"{readme}: the NGSIM attribution is missing")
    return [os.path.basename(f) for f in files]


def rollout_digest() -> dict:
    """A fixed rollout: three episodes of the held-out split, actions from a seeded generator;
    the digest covers every observation byte, reward and flag."""
    import gymnasium as gym
    import numpy as np
    from gymnasium.utils.env_checker import check_env

    import pmp_gym  # noqa: F401  (registers pmp/NGSIM-v0)

    env = gym.make("pmp/NGSIM-v0", split="test")
    check_env(env.unwrapped, skip_render_check=True)
    rng = np.random.default_rng(11)
    h = hashlib.sha256()
    steps = 0
    total = 0.0
    truncated_episodes = 0
    obs, _ = env.reset(seed=5)
    for _ in range(3):
        while True:
            action = int(rng.integers(0, 20)) if rng.random() < 0.2 else pmp_gym.CRUISE
            obs, reward, terminated, truncated, info = env.step(action)
            h.update(obs["grid"].tobytes())
            h.update(obs["ego"].tobytes())
            h.update(struct.pack("<d??", reward, terminated, truncated))
            steps += 1
            total += reward
            if terminated or truncated:
                truncated_episodes += int(truncated)
                obs, _ = env.reset()
                break
    if truncated_episodes != 3:
        fail(f"rollout: {truncated_episodes} of 3 episodes ended truncated (their recordings end)")
    return {"steps": steps, "reward_sum": round(total, 6), "sha256": h.hexdigest()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--not-under", required=True, help="the source tree (python/) the package must not be imported from")
    parser.add_argument("--write", help="write the rollout's digest to this file")
    parser.add_argument("--compare", help="compare the rollout's digest with this file")
    args = parser.parse_args()

    package_dir = check_location(args.not_under)
    meta = check_metadata()
    data = check_data(package_dir)
    digest = rollout_digest()
    report = {"package": package_dir, "metadata": meta, "data": data, "rollout": digest}
    print(json.dumps(report, indent=2))
    if args.write:
        with open(args.write, "w", encoding="utf-8") as fh:
            json.dump(digest, fh)
    if args.compare:
        with open(args.compare, encoding="utf-8") as fh:
            other = json.load(fh)
        if other != digest:
            fail(f"rollout differs from {args.compare}: {other} here {digest}")
        print(f"installed_check: the rollout equals {args.compare}'s ({digest['steps']} steps)")


if __name__ == "__main__":
    main()
