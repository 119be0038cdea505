"""Gymnasium views of the simulator in state mode: ``NavEnv`` (one robot, gymnasium.Env) and ``NavVectorEnv``
(N robots stepped by one VecEnv, gymnasium.vector.VectorEnv with same-step auto-reset).

Episode k of seed s is the same start pose and target as everywhere else in vlnav (common.task.episode_spec):
``reset(seed=s)`` restarts the count at ``first_episode``; later resets take the next indices.
Observations are the privileged state vector (``common.task.STATE_FIELDS``); actions are the two wheel
commands in [-1, 1]. ``info`` carries the instruction, the direction word, the target and, at the end of an
episode, its outcome and summary.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from common import task as task_mod
from common.task import Task

STATE_BOUND = 50.0
"""Bound of every state value in the observation space: positions stay within the arena (metres),
speeds within a few m/s and rad/s; a finite box keeps normalising wrappers and checkers happy."""


def _spaces() -> tuple[gym.spaces.Box, gym.spaces.Box]:
    obs = gym.spaces.Box(-STATE_BOUND, STATE_BOUND, shape=(task_mod.state_dim,), dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    return obs, act


def _task(task: Task | str) -> Task:
    return task_mod.get_profile(task) if isinstance(task, str) else task


class NavEnv(gym.Env):
    """One robot of ``task`` (a Task or a profile name) as a gymnasium.Env over the privileged state."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        task: Task | str = "paper",
        seed: int = 0,
        first_episode: int = 0,
        episode_stride: int = 1,
        render_mode: str | None = None,
    ) -> None:
        from common.env import VecEnv

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if episode_stride < 1 or first_episode < 0:
            raise ValueError(
                f"first_episode must be >= 0 and episode_stride >= 1, got {first_episode!r}, {episode_stride!r}"
            )
        self.task = _task(task)
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces()
        self.sim = VecEnv(self.task, 1, obs_mode="state")
        self._seed, self._first, self._stride = int(seed), int(first_episode), int(episode_stride)
        self._episode = self._first

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._seed, self._episode = int(seed), self._first
        episode = int(options["episode"]) if options and "episode" in options else self._episode
        self.sim.reset(0, self._seed, episode)
        self._episode = episode + self._stride
        return self._obs()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        result = self.sim.step(np.asarray(action, dtype=np.float64).reshape(1, 2))
        obs, info = self._obs()
        if result.done[0]:
            info["outcome"] = result.outcome[0]
            info["episode_summary"] = self.sim.episode_summary(0)
        truncated = bool(result.truncated[0])
        return obs, float(result.reward[0]), bool(result.done[0]) and not truncated, truncated, info

    def render(self) -> np.ndarray | None:
        return self.sim.render_top(0) if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.sim.close()

    def _obs(self) -> tuple[np.ndarray, dict[str, Any]]:
        o = self.sim.observe()
        info = {
            "instruction": o.instructions[0],
            "direction": o.directions[0],
            "target": int(o.targets[0]),
            "episode": self._episode - self._stride,
            "episode_steps": int(o.episode_steps[0]),
        }
        return o.state[0].copy(), info


class NavVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` robots in one VecEnv; finished envs restart at once with the next episode index
    (SAME_STEP auto-reset: ``infos["final_obs"]`` and ``infos["final_info"]`` hold the ended episodes)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, task: Task | str = "paper", num_envs: int = 8, seed: int = 0, first_episode: int = 0) -> None:
        from common.env import VecEnv

        self.task = _task(task)
        self.num_envs = int(num_envs)
        self.sim = VecEnv(self.task, self.num_envs, obs_mode="state")
        self.single_observation_space, self.single_action_space = _spaces()
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._seed, self._first = int(seed), int(first_episode)
        self._next = self._first

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._seed = int(seed)
        self._next = self._first
        for i in range(self.num_envs):
            self._start(i)
        o = self.sim.observe()
        return o.state.copy(), {"instruction": np.array(o.instructions, dtype=object)}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        result = self.sim.step(np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2))
        done = result.done.copy()
        truncated = result.truncated.copy()
        infos: dict[str, Any] = {}
        if done.any():
            final = self.sim.observe(np.flatnonzero(done))
            final_obs = np.zeros((self.num_envs, task_mod.state_dim), dtype=np.float32)
            final_obs[done] = final.state
            final_info = np.array([None] * self.num_envs, dtype=object)
            for i in np.flatnonzero(done):
                final_info[i] = self.sim.episode_summary(int(i))
                self._start(int(i))
            infos.update(final_obs=final_obs, _final_obs=done.copy(), final_info=final_info, _final_info=done.copy())
        o = self.sim.observe()
        infos["instruction"] = np.array(o.instructions, dtype=object)
        return o.state.copy(), result.reward.copy(), done & ~truncated, truncated, infos

    def close_extras(self, **kwargs: Any) -> None:
        self.sim.close()

    def _start(self, env_id: int) -> None:
        self.sim.reset(env_id, self._seed, self._next)
        self._next += 1
