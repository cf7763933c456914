"""The Memory Neuron Network inside pmp/NGSIM-v0 without a pmp-written cache: `predictor=DIR`
reads a checkpoint `pmp train predictor` wrote and predicts in Rust without libtorch. Its
predictions must be pmp's own (the cache `pmp evaluate` writes with the same checkpoint), and
not constant velocity's."""

import os
import subprocess
import tempfile
import unittest

import numpy as np

import pmp_gym

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PMP = os.path.join(ROOT, "target", "release", "pmp")


def future_channels(env, steps=60):
    """The future occupancy of the first test episode over `steps` steps of cruising."""
    obs, _ = env.reset(options={"episode": 0})
    out = [obs["grid"][30:]]
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(pmp_gym.CRUISE)
        out.append(obs["grid"][30:])
        if terminated or truncated:
            break
    return np.stack(out)


class PredictorTest(unittest.TestCase):
    def test_an_mnn_checkpoint_predicts_in_the_environment_as_in_pmp(self):
        self.assertTrue(os.access(PMP, os.X_OK), f"{PMP} is missing: build it first (make release)")
        with tempfile.TemporaryDirectory() as out:
            predictor = os.path.join(out, "predictor")
            cache = os.path.join(out, "cache")
            subprocess.run([PMP, "train", "predictor", "--out", predictor, "--epochs", "1"],
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
            # pmp writes its cache of the same checkpoint's predictions while it evaluates.
            subprocess.run([PMP, "evaluate", "--policy", "follower", "--predictor", predictor,
                            "--cache", cache, "--episodes", "1", "--json"],
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
            files = [f for f in os.listdir(cache) if f.endswith(".bin")]
            self.assertEqual(len(files), 1, f"one cache file expected in {os.listdir(cache)}")

            mnn = pmp_gym.NgsimEnv(split="test", predictor=predictor)
            self.assertTrue(mnn.predictor_id.startswith("mnn-"), mnn.predictor_id)
            self.assertIn(mnn.predictor_id, files[0], "the ids of pmp and the gym differ")
            cached = pmp_gym.NgsimEnv(split="test", prediction_cache=os.path.join(cache, files[0]),
                                      predictor_id=mnn.predictor_id)
            cv = pmp_gym.NgsimEnv(split="test")

            ours, theirs, constant = future_channels(mnn), future_channels(cached), future_channels(cv)
            self.assertEqual(ours.shape, theirs.shape)
            # The same predictions to a centimetre's rounding: the probabilities agree.
            self.assertLess(np.abs(ours - theirs).max(), 0.02)
            # ... and they are the MNN's: constant velocity fills other cells.
            self.assertGreater(np.abs(ours - constant).max(), 0.05)

            with self.assertRaisesRegex(ValueError, "predictor"):
                pmp_gym.NgsimEnv(predictor=os.path.join(out, "missing"))
            with self.assertRaisesRegex(ValueError, "not both"):
                pmp_gym.NgsimEnv(predictor=predictor, prediction_cache=os.path.join(cache, files[0]))


if __name__ == "__main__":
    unittest.main()
