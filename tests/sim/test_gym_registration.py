"""`vlnav/Nav-v0` through gymnasium: registered by the `gymnasium.envs` entry point, pixels observations as a
Dict (image, instruction, state) that gymnasium's own checker accepts, and one vector adapter behind both the
gymnasium vector env and the PPO expert's SB3 VecEnv."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import entry_points

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

from vlnav.common.task import episode_spec, get_profile, state_dim


def test_the_entry_point_registers_the_env_in_a_fresh_interpreter():
    (ep,) = [e for e in entry_points(group="gymnasium.envs") if e.name == "vlnav"]
    # A fresh process: nothing of vlnav imported before the entry point is loaded the way a plugin loader does.
    code = (
        "import gymnasium as gym\n"
        "from importlib.metadata import entry_points\n"
        "assert 'vlnav/Nav-v0' not in gym.registry\n"
        "[ep] = [e for e in entry_points(group='gymnasium.envs') if e.name == 'vlnav']\n"
        "ep.load()()\n"
        "env = gym.make('vlnav/Nav-v0', profile='reference')\n"
        "print(env.unwrapped.task.name)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "reference" and ep.value == "vlnav.common.gym_env:register_envs"


def test_make_by_module_path_imports_and_registers():
    code = (
        "import gymnasium as gym; e = gym.make('vlnav.common.gym_env:vlnav/Nav-v0'); print(e.observation_space.shape)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str((state_dim,))


def test_pixels_env_passes_the_gymnasium_checker():
    import vlnav.common.gym_env  # noqa: F401  registers vlnav/Nav-v0

    env = gym.make("vlnav/Nav-v0", profile="paper", obs_mode="pixels", task_overrides={"image_size_px": 32})
    assert isinstance(env.observation_space, gym.spaces.Dict)
    assert set(env.observation_space.spaces) == {"image", "instruction", "state"}
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=4)
    spec = episode_spec(env.unwrapped.task, 4, 0)
    assert obs["image"].shape == (32, 32, 3) and obs["image"].dtype == np.uint8 and obs["image"].std() > 0
    assert (
        obs["instruction"] == info["instruction"] and env.unwrapped.task.sphere_names[spec.target] in obs["instruction"]
    )
    np.testing.assert_allclose(obs["state"][:2], [spec.x, spec.y], atol=1e-5)
    assert obs in env.observation_space
    env.close()


def test_vector_env_from_gymnasium_runs_the_same_episodes():
    import vlnav.common.gym_env  # noqa: F401

    envs = gym.make_vec(
        "vlnav/Nav-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        task=get_profile("paper", max_steps=2, image_size_px=16),
        obs_mode="pixels",
        seed=7,
    )
    obs, _ = envs.reset()
    assert obs["image"].shape == (2, 16, 16, 3) and len(obs["instruction"]) == 2
    envs.step(np.zeros((2, 2), np.float32))
    obs, _, terminated, truncated, infos = envs.step(np.zeros((2, 2), np.float32))
    assert truncated.all() and not terminated.any()
    assert [s["episode"] for s in infos["final_info"]] == [0, 1]
    assert infos["final_obs"][0]["image"].shape == (16, 16, 3)
    spec = episode_spec(envs.unwrapped.task, 7, 2)  # env 0 went on with the next episode index
    np.testing.assert_allclose(obs["state"][0, :2], [spec.x, spec.y], atol=1e-5)
    envs.close()


def test_the_sb3_vec_env_is_a_view_of_the_gymnasium_vector_env():
    from vlnav.common.gym_env import NavVectorEnv
    from vlnav.services.expert import StateVecEnv, state_features

    task = get_profile("paper", max_steps=5)
    sb3 = StateVecEnv(task, 3, seed=2)
    nav = NavVectorEnv(task, 3, seed=2)
    assert isinstance(sb3.nav, NavVectorEnv)
    np.testing.assert_array_equal(sb3.reset(), state_features(nav.reset()[0], task))
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(12):
        a = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        sb3.step_async(a)
        obs, reward, dones, infos = sb3.step_wait()
        state, r2, term, trunc, nav_infos = nav.step(a)
        np.testing.assert_array_equal(obs, state_features(state, task))
        np.testing.assert_array_equal(reward, r2)
        np.testing.assert_array_equal(dones, term | trunc)
        for i in np.flatnonzero(dones):
            ended += 1
            assert infos[i]["outcome"] == nav_infos["final_info"][i]["outcome"]
            assert infos[i]["TimeLimit.truncated"] == bool(trunc[i])
    assert ended >= 6 and len(sb3.episode_outcomes) == ended
    sb3.close()
    nav.close()
