"""Test-only gymnasium envs, made through the 'module:EnvName-v0' id form."""

import gymnasium as gym
import numpy as np


class NanRewardPendulum(gym.Wrapper):
    """Pendulum whose reward turns NaN after `nan_after` steps: a non-finite loss must stop the run."""

    def __init__(self, nan_after=300):
        super().__init__(gym.make("Pendulum-v1"))
        self.nan_after, self.steps = nan_after, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, (np.nan if self.steps > self.nan_after else reward), terminated, truncated, info


class ShortPendulum(gym.Wrapper):
    """Pendulum with 7-step episodes: many episode ends in a few steps."""

    def __init__(self):
        super().__init__(gym.make("Pendulum-v1", max_episode_steps=7))


gym.register("NanReward-v0", entry_point=NanRewardPendulum)
gym.register("ShortPendulum-v0", entry_point=ShortPendulum)
