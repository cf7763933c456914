#!/usr/bin/env python3
"""Environment steps per second through Gymnasium's Python API: pmp/NGSIM-v0 (this project's
Rust simulator, real NGSIM traffic, the 60x13x3 context grid) against highway-env's highway-v0
and highway-fast-v0 (its default kinematics observation and config) on the same machine, one environment, one
process, random actions, REPEATS timed blocks of SECONDS each (median, after a warm-up).

    scripts/bench-gym.sh          (sets up .venv-gym-bench with highway-env on first use)
"""

import argparse
import json
import statistics
import time

import gymnasium as gym
import numpy as np


def rate(env, seconds, rng):
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while True:
        _, _, term, trunc, _ = env.step(int(rng.integers(0, env.action_space.n)))
        n += 1
        if term or trunc:
            env.reset()
        if n % 64 == 0 and time.perf_counter() - t0 >= seconds:
            return n / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import pmp_gym  # noqa: F401  (registers pmp/NGSIM-v0)
    import highway_env  # noqa: F401  (registers highway-v0)

    gym.register_envs(highway_env)
    # (environment, simulated seconds per step)
    envs = {
        "pmp/NGSIM-v0 (60x13x3 grid + ego state, real US-101 traffic)": (gym.make("pmp/NGSIM-v0"), 0.1),
        "highway-v0 (highway-env defaults: kinematics of 5 vehicles)": (gym.make("highway-v0"), 1.0),
        "highway-fast-v0 (highway-env's fast variant)": (gym.make("highway-fast-v0"), 1.0),
    }
    rng = np.random.default_rng(0)
    out = {}
    for name, (env, dt) in envs.items():
        rate(env, 0.5, rng)
        runs = [rate(env, args.seconds, rng) for _ in range(args.repeats)]
        med = statistics.median(runs)
        out[name] = {"steps_per_s_median": round(med, 1), "simulated_s_per_s": round(med * dt, 1),
                     "runs": [round(r, 1) for r in runs]}
        print(f"{name}: {med:,.1f} steps/s, {med * dt:,.1f} simulated s/s "
              f"(runs {', '.join(f'{r:,.1f}' for r in runs)})", flush=True)
    names = list(out)
    ratio = out[names[0]]["simulated_s_per_s"] / out[names[2]]["simulated_s_per_s"]
    print(f"simulated time per second, pmp/NGSIM-v0 over highway-fast-v0: {ratio:,.0f}x")
    print(json.dumps({"bench": "gym", "results": out, "ratio": ratio}))


if __name__ == "__main__":
    main()
