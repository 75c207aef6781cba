"""Tiny environments for the tests, registered with gymnasium so that Minari datasets and ``make_oos_env`` can
recover them by id."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ChainEnv(gym.Env):
    """Observation t / length, reward 1 per step whatever the action (in [-action_high, action_high]), terminated
    after ``length`` steps.

    The discounted return from step t is ``(1 - gamma ** (length - t)) / (1 - gamma)`` for every action.
    """

    def __init__(
        self,
        length: int = 5,
        action_high: float = 1.0,
        action_shape: tuple[int, ...] = (1,),
        observation_shape: tuple[int, ...] = (1,),
        image: bool = False,
    ):
        self.length = length
        self.image = image  # uint8 observations round(255 t / length) of observation_shape, an SB3 image space
        high, dtype = (255, np.uint8) if image else (1.0, np.float32)
        self.observation_space = spaces.Box(0, high, observation_shape, dtype)
        self.action_space = spaces.Box(-action_high, action_high, action_shape, np.float32)
        self.t = 0

    def _obs(self) -> np.ndarray:
        value = round(255 * self.t / self.length) if self.image else self.t / self.length
        return np.full(self.observation_space.shape, value, dtype=self.observation_space.dtype)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), 1.0, self.t >= self.length, False, {}


class PointMassEnv(gym.Env):
    """A 2-D point: s' = s + 0.5 a + small noise; reward -|s'|. Start uniform in [-1, 1]^2."""

    def __init__(self):
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.state = np.zeros(2, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        noise = 0.01 * self.np_random.standard_normal(2)
        self.state = (self.state + 0.5 * np.clip(action, -1, 1) + noise).astype(np.float32)
        return self.state.copy(), -float(np.linalg.norm(self.state)), False, False, {}


class CountingEnv(gym.Env):
    """Observation = number of inner steps; reward = 1 per inner step; terminates after ``terminate_at`` steps."""

    def __init__(self, terminate_at: int = 1000):
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.terminate_at = terminate_at
        self.n_steps = 0
        self.actions: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.n_steps = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.n_steps += 1
        self.actions.append(np.asarray(action))
        return np.array([self.n_steps], np.float32), 1.0, self.n_steps >= self.terminate_at, False, {}


#: CountingEnv behind a 10-step time limit (the OOS tests).
COUNTING_ID = "OOSCounting-v0"

gym.register("ToyChain-v0", entry_point="tests.toy_envs:ChainEnv")
gym.register("ToyChainWide-v0", entry_point="tests.toy_envs:ChainEnv", kwargs={"action_high": 4.0})
gym.register("ToyChainUnbounded-v0", entry_point="tests.toy_envs:ChainEnv", kwargs={"action_high": float("inf")})
gym.register("ToyChainFixed-v0", entry_point="tests.toy_envs:ChainEnv", kwargs={"action_high": 0.0})  # low == high
gym.register("ToyChainMatrix-v0", entry_point="tests.toy_envs:ChainEnv", kwargs={"action_shape": (1, 2)})
gym.register("ToyChainGrid-v0", entry_point="tests.toy_envs:ChainEnv", kwargs={"observation_shape": (2, 3)})
gym.register(
    "ToyChainImage-v0", entry_point="tests.toy_envs:ChainEnv", kwargs={"observation_shape": (3, 8, 8), "image": True}
)
gym.register(  # channel-last: SB3 transposes such an env's images
    "ToyChainImageHWC-v0", entry_point="tests.toy_envs:ChainEnv", kwargs={"observation_shape": (8, 8, 3), "image": True}
)
gym.register("ToyPointMass-v0", entry_point="tests.toy_envs:PointMassEnv", max_episode_steps=20)
gym.register(COUNTING_ID, entry_point="tests.toy_envs:CountingEnv", max_episode_steps=10)
gym.register(
    "OOSCountingShort-v0", entry_point="tests.toy_envs:CountingEnv", max_episode_steps=10, kwargs={"terminate_at": 12}
)
