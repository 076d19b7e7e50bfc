"""Tests of the pixel goal-reaching envs (FetchReach, Meta-World reach)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

from sb3_epr.wrappers import PixelGoalEnv, register_envs
from sb3_epr.wrappers.pixels import PIXEL_ENVS

register_envs()

SIZE = 32


@pytest.mark.parametrize("env_id", list(PIXEL_ENVS))
def test_check_env_and_spaces(env_id: str) -> None:
    env = gym.make(env_id, width=SIZE, height=SIZE)
    check_env(env, warn=False)
    obs, info = env.reset(seed=0)
    image_only = gym.spec(env_id).kwargs["image_only"]
    if image_only:
        assert isinstance(env.observation_space, gym.spaces.Box)
        image = obs
    else:
        assert isinstance(env.observation_space, gym.spaces.Dict)
        assert set(env.observation_space.spaces) == {"image", "goal"}
        goal_space = env.observation_space["goal"]
        assert goal_space.shape == (3,) and goal_space.dtype == np.float32
        assert obs["goal"].shape == (3,) and obs["goal"].dtype == np.float32
        image = obs["image"]
    image_space = env.observation_space if image_only else env.observation_space["image"]
    assert image_space.shape == (3, SIZE, SIZE) and image_space.dtype == np.uint8
    assert image.shape == (3, SIZE, SIZE) and image.dtype == np.uint8
    assert image.std() > 0  # not a blank frame
    assert info["goal_distance"] > 0
    # not mistaken for a goal-conditioned env
    assert isinstance(env.unwrapped, PixelGoalEnv)
    assert not hasattr(env.unwrapped, "compute_reward")
    env.close()


def _run_episode_part(env: gym.Env, n_steps: int, action: np.ndarray) -> tuple[list, list]:
    obs_list, info_list = [], []
    obs, info = env.reset(seed=0)
    obs_list.append(obs)
    info_list.append(info)
    for _ in range(n_steps):
        obs, _, _, _, info = env.step(action)
        obs_list.append(obs)
        info_list.append(info)
    return obs_list, info_list


def _check_min_distance(infos: list) -> None:
    distances = np.array([info["goal_distance"] for info in infos])
    np.testing.assert_allclose([info["min_goal_distance"] for info in infos], np.minimum.accumulate(distances))


def test_fetch_reach_goal_distance_and_images() -> None:
    env = gym.make("FetchReachPixels-v4", width=SIZE, height=SIZE)
    base = env.unwrapped.base_env
    obs, info = env.reset(seed=1)
    raw = base._get_obs()
    assert info["goal_distance"] == pytest.approx(np.linalg.norm(raw["achieved_goal"] - raw["desired_goal"]))
    np.testing.assert_allclose(obs["goal"], raw["desired_goal"], rtol=1e-6)
    first_image = obs["image"].copy()
    infos = [info]
    for _ in range(10):
        obs, _, _, _, info = env.step(np.array([1.0, 1.0, 1.0, 0.0], dtype=np.float32))
        raw = base._get_obs()
        assert info["goal_distance"] == pytest.approx(np.linalg.norm(raw["achieved_goal"] - raw["desired_goal"]))
        # consistent with the env's own success criterion (distance < 0.05)
        assert info["is_success"] == float(info["goal_distance"] < base.distance_threshold)
        np.testing.assert_allclose(obs["goal"], raw["desired_goal"], rtol=1e-6)
        infos.append(info)
    # the arm moved, so did the image
    assert np.abs(obs["image"].astype(int) - first_image.astype(int)).sum() > 0
    assert len({round(i["goal_distance"], 6) for i in infos}) > 1
    _check_min_distance(infos)
    # The frame is the env's render, channel first
    np.testing.assert_array_equal(obs["image"], env.render().transpose(2, 0, 1))
    # min distance is reset with the episode
    _, info = env.reset(seed=2)
    assert info["min_goal_distance"] == info["goal_distance"]
    env.close()


def test_fetch_default_size() -> None:
    env = gym.make("FetchReachPixelsImage-v4")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 84, 84)
    env.close()


def test_metaworld_goal_distance_and_images() -> None:
    env = gym.make("MetaWorldReachPixels-v3", width=SIZE, height=SIZE)
    base = env.unwrapped.base_env
    obs, info = env.reset(seed=0)
    # tcp_center (between the fingers) is the point used by Meta-World's reward and success
    assert info["goal_distance"] == pytest.approx(np.linalg.norm(base.tcp_center - base._target_pos))
    np.testing.assert_allclose(obs["goal"], base._target_pos, rtol=1e-6)
    first_image = obs["image"].copy()
    infos = [info]
    for _ in range(10):
        obs, _, _, _, info = env.step(np.array([1.0, -1.0, 1.0, 0.0], dtype=np.float32))
        assert info["goal_distance"] == pytest.approx(np.linalg.norm(base.tcp_center - base._target_pos))
        # Meta-World's own reach distance (tcp to target) and success criterion
        assert info["goal_distance"] == pytest.approx(info["obj_to_target"])
        assert info["success"] == float(info["goal_distance"] <= 0.05)
        # the end-effector position of the state observation is within a few cm of the tcp
        assert np.linalg.norm(base._get_obs()[:3] - base.tcp_center) < 0.1
        infos.append(info)
    assert np.abs(obs["image"].astype(int) - first_image.astype(int)).sum() > 0
    assert len({round(i["goal_distance"], 6) for i in infos}) > 1
    _check_min_distance(infos)
    # flipped vertically (Meta-World's corner cameras render upside down)
    np.testing.assert_array_equal(obs["image"], env.render()[::-1].transpose(2, 0, 1))
    env.close()


def test_render_mode_human_rejected() -> None:
    with pytest.raises(ValueError, match="render_mode"):
        gym.make("FetchReachPixels-v4", render_mode="human")
