#!/usr/bin/env python3
"""A DDQN checkpoint of this project in plain PyTorch, driving pmp/NGSIM-v0.

A checkpoint directory (`pmp checkpoints download`, or a learner's `checkpoints/` folder) holds
`weights.safetensors` (the frozen encoder under `encoder.*`, the Q head under `q.*`) and
`manifest.json` (the architecture under `config`). This file rebuilds the network from the
manifest with torch.nn, loads the tensors by name, and acts greedily on the environment's
observations, each decision held for the checkpoint's decision period and near ties broken
toward comfort by its comfort margin and guarded against leaving the road when it was trained
so, as `pmp evaluate` does.

    .venv/bin/python python/examples/torch_policy.py CHECKPOINT_DIR [--split test] [--episodes 5]
"""

import argparse
import json
import math
import os

import gymnasium as gym
import numpy as np
import torch
from safetensors.torch import load_file

import pmp_gym  # noqa: F401  (registers pmp/NGSIM-v0)


class Encoder(torch.nn.Module):
    """The imitation network's encoder: two 3-D convolutions over (time, row, lane), strided in
    time only, then a linear layer to the embedding; ReLU after each."""

    def __init__(self, cfg):
        super().__init__()
        (k1, s1), (k2, s2) = cfg["conv1_time"], cfg["conv2_time"]
        c1, c2 = cfg["conv1_channels"], cfg["conv2_channels"]
        self.conv1 = torch.nn.Conv3d(1, c1, (k1, 3, 3), stride=(s1, 1, 1), padding=(0, 1, 1))
        self.conv2 = torch.nn.Conv3d(c1, c2, (k2, 3, 3), stride=(s2, 1, 1), padding=(0, 1, 1))
        t1 = (60 - k1) // s1 + 1
        t2 = (t1 - k2) // s2 + 1
        self.fc = torch.nn.Linear(c2 * t2 * 13 * 3, cfg["embedding"])

    def forward(self, grids):  # [N, 60, 13, 3]
        x = grids.unsqueeze(1)
        x = torch.relu(self.conv1(x))
        x = torch.relu(self.conv2(x))
        return torch.relu(self.fc(x.flatten(1)))


class QNetwork(torch.nn.Module):
    """Encoder, then (with the ego state beside the embedding) three linear layers to the 20
    actions' Q values."""

    def __init__(self, config):
        super().__init__()
        ddqn = config["ddqn"]
        self.ego_state = bool(ddqn.get("ego_state", False))
        self.decision_period = int(ddqn.get("decision_period", 1))
        # Checkpoints from before the margin existed decided by the plain argmax.
        self.comfort_margin = float(ddqn.get("comfort_margin", 0.0))
        # Checkpoints from before the road guard existed decided without it.
        self.road_guard = bool(ddqn.get("road_guard", False))
        self.encoder = Encoder(config["encoder"])
        width = config["encoder"]["embedding"] + (pmp_gym.EGO_FEATURES if self.ego_state else 0)
        h1, h2 = ddqn["hidden"]
        self.q = torch.nn.ModuleDict({
            "fc1": torch.nn.Linear(width, h1),
            "fc2": torch.nn.Linear(h1, h2),
            "fc3": torch.nn.Linear(h2, pmp_gym.ACTIONS),
        })

    def forward(self, grids, ego=None):
        x = self.encoder(grids)
        if self.ego_state:
            x = torch.cat([x, ego], dim=1)
        x = torch.relu(self.q["fc1"](x))
        x = torch.relu(self.q["fc2"](x))
        return self.q["fc3"](x)


def load_policy(checkpoint_dir):
    """The checkpoint's Q network, its weights loaded and checked name by name."""
    with open(os.path.join(checkpoint_dir, "manifest.json")) as f:
        manifest = json.load(f)
    if manifest.get("kind") != "ddqn":
        raise ValueError(f"{checkpoint_dir}: a {manifest.get('kind')!r} checkpoint, not a DDQN one")
    net = QNetwork(manifest["config"])
    tensors = load_file(os.path.join(checkpoint_dir, "weights.safetensors"))
    missing, unexpected = net.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise ValueError(f"{checkpoint_dir}: missing tensors {missing}, unexpected {unexpected}")
    return net.eval()


def is_jerk_after(action, prev):
    """Whether joint action `action` (lateral * 4 + longitudinal) after `prev` is a jerk: either
    index moves by more than one place."""
    return abs(action // 4 - prev // 4) > 1 or abs(action % 4 - prev % 4) > 1


def comfortable_greedy(q, prev, margin):
    """pmp's greedy decision (`pmp_model::ddqn::comfortable_greedy`): the argmax of `q` (the first
    of equal values, finite values only), except that when it would be a jerk after `prev` and a
    decision that is not one has a Q value within `margin` of the best, the best of those."""
    q = [float(v) for v in q]
    finite = [i for i, v in enumerate(q) if math.isfinite(v)]
    if not finite:
        return pmp_gym.CRUISE
    best = lambda ids: max(ids, key=lambda i: (q[i], -i))
    top = best(finite)
    if prev is None or margin <= 0.0 or not is_jerk_after(top, prev):
        return top
    smooth = [i for i in finite if not is_jerk_after(i, prev)]
    if smooth and q[best(smooth)] >= q[top] - margin:
        return best(smooth)
    return top


def drive(net, env, episode, decisions=None):
    """One episode of `env` (index `episode` of its split) under the greedy policy; returns the
    per-step info dicts. Each decision taken is appended to `decisions` when one is given."""
    obs, _ = env.reset(options={"episode": episode})
    steps, infos, action = 0, [], pmp_gym.CRUISE
    with torch.no_grad():
        while True:
            if steps % net.decision_period == 0:
                grid = torch.from_numpy(np.array(obs["grid"])).unsqueeze(0)
                ego = torch.from_numpy(np.array(obs["ego"])).unsqueeze(0)
                prev = action if steps > 0 else None
                action = comfortable_greedy(net(grid, ego)[0].tolist(), prev, net.comfort_margin)
                if net.road_guard:
                    action = env.unwrapped.road_guard(action, net.decision_period)
                if decisions is not None:
                    decisions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            infos.append(info)
            if terminated or truncated:
                return infos


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("--split", default="test")
    ap.add_argument("--episodes", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    net = load_policy(args.checkpoint)
    env = gym.make("pmp/NGSIM-v0", split=args.split).unwrapped
    infos = [i for e in range(min(args.episodes, env.episodes)) for i in drive(net, env, e)]
    pct = lambda k: 100.0 * sum(bool(i[k]) for i in infos) / len(infos)
    print(f"{len(infos)} steps: off road {pct('off_road'):.1f} %, near collision "
          f"{pct('near_collision'):.1f} %, uncomfortable {pct('uncomfortable'):.1f} %, "
          f"mean reward {np.mean([i['r_dis'] + i['r_imit'] + i['r_off_road'] for i in infos]):.2f}")


if __name__ == "__main__":
    main()
