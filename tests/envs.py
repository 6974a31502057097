"""Test-only gymnasium envs, made through the 'module:EnvName-v0' id form."""

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv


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


class CountingPendulum(PendulumEnv):
    """Pendulum with state of its own beyond `state` (a step count): its episodes cannot be saved from `state` alone."""

    def step(self, action):
        self.count = getattr(self, "count", 0) + 1
        return super().step(action)


gym.register("NanReward-v0", entry_point=NanRewardPendulum)
gym.register("CountingPendulum-v0", entry_point=CountingPendulum, max_episode_steps=200)
gym.register("ShortPendulum-v0", entry_point=ShortPendulum)
# HalfCheetah with 60-step episodes: a video of MuJoCo's offscreen renderer in seconds, not 1000 frames.
gym.register("ShortCheetah-v0", entry_point="gymnasium.envs.mujoco.half_cheetah_v4:HalfCheetahEnv", max_episode_steps=60)


class CounterEnv(gym.Env):
    """obs = (episode index, step in episode, 0): lets a test check every window it sees.

    Episodes are truncated after 7 steps; odd episodes terminate at step 5 instead.
    """

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

    def __init__(self):
        self.episode, self.t = -1, 0

    def _obs(self):
        return np.array([self.episode, self.t, 0.0], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        terminated = self.episode % 2 == 1 and self.t == 5
        truncated = self.t == 7 and not terminated
        return self._obs(), -float(abs(action[0])), terminated, truncated, {}


gym.register("Counter-v0", entry_point=CounterEnv)
