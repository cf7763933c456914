"""A DDQN checkpoint trained by `pmp local` loads in plain PyTorch (python/examples/
torch_policy.py) and drives pmp/NGSIM-v0 exactly as `pmp evaluate` drives the same checkpoint
on the same held-out vehicles: the same steps and the same metrics."""

import collections
import json
import os
import subprocess
import sys
import tempfile
import unittest

import gymnasium as gym

import pmp_gym  # noqa: F401

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PMP = os.path.join(ROOT, "target", "release", "pmp")
sys.path.insert(0, os.path.join(ROOT, "python", "examples"))
import torch_policy  # noqa: E402


class CheckpointTest(unittest.TestCase):
    def test_a_checkpoint_drives_in_pytorch_as_pmp_evaluate_drives_it(self):
        self.assertTrue(os.access(PMP, os.X_OK), f"{PMP} is missing: build it first (make release)")
        with tempfile.TemporaryDirectory() as out:
            subprocess.run([PMP, "local", "--out", out, "--updates-per-phase", "1500", "--eval-episodes", "2",
                            "--min-replay", "500", "--progress-every", "1000"],
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
            ckdir = os.path.join(out, "learner", "checkpoints")
            final = sorted(d for d in os.listdir(ckdir) if d.startswith("ddqn-p0-"))[-1]
            path = os.path.join(ckdir, final)

            net = torch_policy.load_policy(path)
            env = gym.make("pmp/NGSIM-v0", split="test").unwrapped
            infos, decisions = [], []
            for e in range(env.episodes):
                for info in torch_policy.drive(net, env, e, decisions):
                    infos.append(info)
            ours = {
                "steps": len(infos),
                "off_road_pct": 100.0 * sum(i["off_road"] for i in infos) / len(infos),
                "near_collision_pct": 100.0 * sum(i["near_collision"] for i in infos) / len(infos),
                "uncomfortable_pct": 100.0 * sum(i["uncomfortable"] for i in infos) / len(infos),
                "mean_reward": sum(i["r_dis"] + i["r_imit"] + i["r_off_road"] for i in infos) / len(infos),
            }
            # The greedy decisions over the held-out vehicles must vary, or the comparison would
            # say little (one vehicle's episode alone may be driven by one decision throughout).
            actions = collections.Counter(decisions)

            ev = subprocess.run([PMP, "evaluate", "--policy", "ddqn", "--checkpoint", path, "--split", "test",
                                 "--json", "--resamples", "10"], check=True, capture_output=True, text=True,
                                timeout=600)
            theirs = json.loads(ev.stdout)["metrics"]["all"]
        self.assertGreaterEqual(len(actions), 2, f"the policy plays one action only: {actions}")
        self.assertEqual(ours["steps"], theirs["steps"])
        for key in ("off_road_pct", "near_collision_pct", "uncomfortable_pct"):
            self.assertAlmostEqual(ours[key], theirs[key]["value"], delta=0.2, msg=key)
        self.assertAlmostEqual(ours["mean_reward"], theirs["mean_reward"], delta=0.01 * abs(theirs["mean_reward"]) + 1e-6)


if __name__ == "__main__":
    unittest.main()
