"""Tests of the Gymnasium environment (`make python` builds and installs it; `make test` runs
these with `python -m unittest discover -s python/tests`)."""

import time
import unittest

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import pmp_gym

HARD_LEFT_CRUISE = 1


def cruise_action():
    return pmp_gym.CRUISE


class EnvTest(unittest.TestCase):
    def test_passes_gymnasiums_checker(self):
        env = gym.make("pmp/NGSIM-v0")
        check_env(env.unwrapped, skip_render_check=True)
        grid_only = pmp_gym.NgsimEnv(observation="grid", split="test")
        check_env(grid_only, skip_render_check=True)

    def test_spaces_and_a_step(self):
        env = gym.make("pmp/NGSIM-v0")
        obs, info = env.reset(seed=0)
        self.assertEqual(obs["grid"].shape, (60, 13, 3))
        self.assertEqual(obs["grid"].dtype, np.float32)
        self.assertEqual(obs["ego"].shape, (pmp_gym.EGO_FEATURES,))
        self.assertTrue(env.observation_space.contains(obs))
        self.assertEqual(env.action_space.n, 20)
        # Occupancy and probabilities: past channels are 0/1, future ones in [0, 1]; the ego
        # itself is never drawn, other vehicles are (within a few seconds on this excerpt).
        self.assertTrue(set(np.unique(obs["grid"][:30])) <= {0.0, 1.0})
        self.assertLessEqual(obs["grid"].max(), 1.0)
        seen = obs["grid"][:30].sum()
        probe = pmp_gym.NgsimEnv()
        probe.reset(seed=0)
        for _ in range(50):
            o, *_ = probe.step(pmp_gym.CRUISE)
            seen = max(seen, o["grid"][:30].sum())
        self.assertGreater(seen, 0.0)
        for key in ("episode", "vehicle", "frame", "ego_position_m", "ego_speed_m_s"):
            self.assertIn(key, info)
        obs, reward, terminated, truncated, info = env.step(0)
        self.assertIsInstance(reward, float)
        self.assertFalse(terminated)
        for key in ("r_dis", "r_imit", "r_off_road", "consensus", "conflict", "accel_m_s2",
                    "uncomfortable", "near_collision", "off_road", "rule_action", "human_action"):
            self.assertIn(key, info)
        self.assertAlmostEqual(reward, info["r_dis"] + info["r_imit"] + info["r_off_road"], places=6)
        self.assertNotEqual(info["consensus"], info["conflict"])

    def test_seeding_repeats_episodes_and_rewards(self):
        def rollout(seed):
            env = pmp_gym.NgsimEnv()
            rng = np.random.default_rng(7)
            out = []
            obs, info = env.reset(seed=seed)
            out.append(info["vehicle"])
            for _ in range(3):
                for _ in range(40):
                    obs, r, term, trunc, info = env.step(int(rng.integers(0, 20)))
                    out.append(round(r, 9))
                    if term or trunc:
                        break
                obs, info = env.reset()
                out.append(info["vehicle"])
            return out, obs["grid"].copy()

        a, ga = rollout(11)
        b, gb = rollout(11)
        c, _ = rollout(12)
        self.assertEqual(a, b)
        np.testing.assert_array_equal(ga, gb)
        self.assertNotEqual(a, c)

    def test_an_episode_is_truncated_where_the_recording_ends(self):
        env = pmp_gym.NgsimEnv(split="test")
        _, info = env.reset(options={"episode": 0})
        steps = 0
        while True:
            _, _, term, trunc, info = env.step(cruise_action())
            steps += 1
            self.assertFalse(term, "without off_road_terminal nothing terminates")
            if trunc:
                break
            self.assertLess(steps, 100_000)
        self.assertEqual(info["steps"], steps)
        self.assertGreater(steps, 10)
        with self.assertRaises(RuntimeError):
            env.step(0)

    def test_off_road_terminal_ends_the_episode_off_the_road(self):
        env = pmp_gym.NgsimEnv(off_road_terminal=True)
        env.reset(seed=3)
        self.assertEqual(pmp_gym.ACTION_LABELS[HARD_LEFT_CRUISE], "hard left / cruise")
        self.assertEqual(pmp_gym.ACTION_LABELS[pmp_gym.CRUISE], "same lane / cruise")
        # Keep steering one way: the ego leaves the road and the episode terminates there.
        for _ in range(2000):
            _, r, term, trunc, info = env.step(HARD_LEFT_CRUISE)
            if term or trunc:
                break
        self.assertTrue(term, "steering off the road must terminate")
        self.assertTrue(info["off_road"])
        self.assertLess(info["r_off_road"], 0.0)

    def test_splits_hold_out_vehicles(self):
        every = pmp_gym.NgsimEnv(split=None).episodes
        test = pmp_gym.NgsimEnv(split="test").episodes
        train = pmp_gym.NgsimEnv(split="train").episodes
        self.assertEqual(test + train, every)
        self.assertAlmostEqual(test / every, 0.2, delta=0.03)

    def test_bad_input_is_a_clear_error(self):
        env = pmp_gym.NgsimEnv()
        env.reset(seed=0)
        with self.assertRaisesRegex(ValueError, "action 20 is not in 0..20"):
            env.step(20)
        with self.assertRaisesRegex(ValueError, "split"):
            pmp_gym.NgsimEnv(split="validation")
        with self.assertRaisesRegex(ValueError, "grid"):
            pmp_gym.NgsimEnv(grid="future")
        with self.assertRaisesRegex(ValueError, "data"):
            pmp_gym.NgsimEnv(data=["/nonexistent/trajectories.csv"])
        with self.assertRaisesRegex(ValueError, "episode"):
            env.reset(options={"episode": 10**6})

    def test_vectorised(self):
        envs = gym.make_vec("pmp/NGSIM-v0", num_envs=4, vectorization_mode="sync")
        obs, _ = envs.reset(seed=5)
        self.assertEqual(obs["grid"].shape, (4, 60, 13, 3))
        obs, rewards, term, trunc, _ = envs.step(np.zeros(4, dtype=np.int64))
        self.assertEqual(rewards.shape, (4,))
        envs.close()

    def test_steps_per_second(self):
        env = pmp_gym.NgsimEnv()
        env.reset(seed=0)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 1.0:
            _, _, term, trunc, _ = env.step(0)
            n += 1
            if term or trunc:
                env.reset()
        rate = n / (time.perf_counter() - t0)
        print(f"\npmp/NGSIM-v0: {rate:,.0f} steps/s through Gymnasium's Python API (one env, one core)")
        self.assertGreater(n, 100)


class StableBaselinesTest(unittest.TestCase):
    def test_sb3_dqn_trains_on_it_end_to_end(self):
        from stable_baselines3 import DQN

        env = pmp_gym.NgsimEnv(split="train")
        model = DQN("MultiInputPolicy", env, learning_starts=300, buffer_size=5000, batch_size=32,
                    train_freq=4, target_update_interval=250, verbose=0, seed=0, device="cpu")
        model.learn(total_timesteps=1500)
        self.assertGreater(model.num_timesteps, 1400)
        self.assertGreater(model._n_updates, 100)
        test = pmp_gym.NgsimEnv(split="test")
        obs, _ = test.reset(seed=1)
        for _ in range(50):
            action, _ = model.predict(obs, deterministic=True)
            self.assertTrue(0 <= int(action) < 20)
            obs, _, term, trunc, _ = test.step(int(action))
            if term or trunc:
                obs, _ = test.reset()


if __name__ == "__main__":
    unittest.main()
