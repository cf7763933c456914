"""PMP-DRL's driving environment as a Gymnasium environment.

The simulator is the project's own Rust one (the same code its actors run): the agent drives one
vehicle of a real NGSIM recording (a unicycle, 20 discrete meta-actions: 5 lateral x 4
longitudinal, index = lateral * 4 + longitudinal, named in ``ACTION_LABELS``; ``CRUISE`` is
"same lane / cruise") among the other vehicles replaying their logs, observes the 60x13x3 context grid
(3 s of past occupancy, 3 s of predicted future occupancy, 13 rows x 3 lanes around it) and its
own state, and is rewarded by the paper's Algorithm 2 (distance, imitation, off-road terms).

    import gymnasium as gym
    import pmp_gym  # registers pmp/NGSIM-v0

    env = gym.make("pmp/NGSIM-v0")                      # the shipped US-101 excerpt
    env = gym.make("pmp/NGSIM-v0", data=["trajectories-0750am-0805am.csv"],
                   window="us-101:0750-0805", split="test", grid="pmp")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Observation: a ``Dict`` with ``grid`` (``Box(0, 1, (60, 13, 3), float32)``) and ``ego``
(``Box(-inf, inf, (8,), float32)``: offset in the lane, position on the road, heading, speed,
route command, lead gap, closing speed, traffic speed); ``observation="grid"`` gives the grid
alone (the paper's state). ``info`` holds the step's reward terms (``r_dis``, ``r_imit``,
``r_off_road``) and the paper's metrics (``accel_m_s2``, ``uncomfortable``, ``near_collision``,
``off_road``), ``consensus`` / ``conflict`` (whether the recorded driver's decision equals the
rule-based one), the rule-based and human actions, the ego's pose.

The future channels come from constant-velocity predictions by default; ``predictor=DIR`` takes
a Memory Neuron Network checkpoint written by ``pmp`` (``pmp train predictor``, or the
``predictor/`` folder of ``pmp pipeline`` and ``pmp reproduce``) and predicts with it here, in Rust,
without libtorch; ``prediction_cache`` reads a cache file ``pmp`` wrote instead.

An episode is one recorded vehicle; it is ``truncated`` when the recording of that vehicle ends
(a time limit, so value targets should bootstrap), ``terminated`` only with
``off_road_terminal=True`` at the first step off the road.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._pmp_gym import ACTION_LABELS, ACTIONS, CRUISE, EGO_FEATURES, Env as _RustEnv

__all__ = ["NgsimEnv", "default_data", "ACTIONS", "ACTION_LABELS", "CRUISE", "EGO_FEATURES"]

GRID_SHAPE = (60, 13, 3)


def default_data() -> list[str]:
    """The NGSIM US-101 excerpt shipped in the package (07:50-08:05, 290 vehicles; FHWA's
    public NGSIM data, see data/README.md beside it for the attribution)."""
    here = os.path.join(os.path.dirname(__file__), "data")
    files = sorted(os.path.join(here, f) for f in os.listdir(here) if ".csv" in f)
    if not files:
        raise FileNotFoundError(f"no NGSIM excerpt in {here}; pass data=[...]")
    return files


class NgsimEnv(gym.Env):
    """The environment; see the module's documentation for the spaces and ``info``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        data: Optional[Sequence[str]] = None,
        window: Optional[str] = None,
        split: Optional[str] = None,
        grid: str = "pmp",
        observation: str = "dict",
        off_road_terminal: bool = False,
        lenient: bool = False,
        prediction_cache: Optional[str] = None,
        predictor_id: Optional[str] = None,
        render_mode: Optional[str] = None,
        predictor: Optional[str] = None,
    ):
        super().__init__()
        if observation not in ("dict", "grid"):
            raise ValueError(f"observation: {observation!r} is neither 'dict' nor 'grid'")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not one of {self.metadata['render_modes']}")
        files = [os.fspath(f) for f in (data if data is not None else default_data())]
        self._env = _RustEnv(
            files,
            window=window,
            split=split,
            grid=grid,
            lenient=lenient,
            off_road_terminal=off_road_terminal,
            prediction_cache=prediction_cache,
            predictor_id=predictor_id,
            predictor=None if predictor is None else os.fspath(predictor),
        )
        self._observation = observation
        self.render_mode = render_mode
        grid_space = spaces.Box(0.0, 1.0, GRID_SHAPE, dtype=np.float32)
        if observation == "dict":
            self.observation_space = spaces.Dict(
                {"grid": grid_space, "ego": spaces.Box(-np.inf, np.inf, (EGO_FEATURES,), dtype=np.float32)}
            )
        else:
            self.observation_space = grid_space
        self.action_space = spaces.Discrete(ACTIONS)
        self._last_grid: Optional[np.ndarray] = None

    @property
    def episodes(self) -> int:
        """Recorded vehicles (episodes) of the split."""
        return self._env.episodes

    @property
    def window(self) -> str:
        return self._env.window

    def _obs(self, grid: bytes, ego: bytes):
        g = np.frombuffer(grid, dtype="<f4").reshape(GRID_SHAPE)
        self._last_grid = g
        if self._observation == "grid":
            return g
        return {"grid": g, "ego": np.frombuffer(ego, dtype="<f4")}

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None):
        super().reset(seed=seed)
        episode = None if options is None else options.get("episode")
        if seed is None and episode is None:
            # Draw from the generator Gymnasium seeded (np_random), so that reset(seed=s)
            # followed by resets without a seed repeats its sequence.
            seed = int(self.np_random.integers(0, 2**63 - 1))
        grid, ego, info = self._env.reset(seed=seed, episode=episode)
        return self._obs(grid, ego), info

    def step(self, action):
        grid, ego, reward, terminated, truncated, info = self._env.step(int(action))
        return self._obs(grid, ego), float(reward), bool(terminated), bool(truncated), info

    @property
    def predictor_id(self) -> str:
        """The id of the model whose predictions fill the future channels (``cv-…`` or ``mnn-…``)."""
        return self._env.predictor_id

    def road_guard(self, action: int, hold: int) -> int:
        """pmp's road guard over a decision: ``action`` itself when holding it for ``hold`` steps
        (then keeping the lane) keeps the ego on the road, else the same longitudinal action with
        the nearest lateral one that does (what a DDQN checkpoint trained with ``road_guard``
        drives)."""
        return self._env.road_guard(int(action), int(hold))

    def render(self):
        """The current grid as an RGB image: past occupancy in blue, predicted future in red,
        rows scaled up so that the 13 x 3 cells are visible."""
        if self.render_mode != "rgb_array" or self._last_grid is None:
            return None
        g = self._last_grid
        past = g[:30].max(axis=0)
        future = g[30:].max(axis=0)
        img = np.zeros((13, 3, 3), dtype=np.uint8)
        img[..., 2] = (past * 255).astype(np.uint8)
        img[..., 0] = (future * 255).astype(np.uint8)
        return np.kron(img, np.ones((16, 32, 1), dtype=np.uint8))


gym.register(id="pmp/NGSIM-v0", entry_point="pmp_gym:NgsimEnv")
