"""Tests of the DM Control envs (``DMC-<domain>-<task>[-sparse|-pomdp]-v0``)."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

from sb3_epr.wrappers import register_envs
from sb3_epr.wrappers.dmc import (
    DEFAULT_SPARSE_THRESHOLD,
    DMC_POMDP_TASKS,
    DMC_SPARSE_TASKS,
    DMC_TASKS,
    dmc_env_id,
    flat_observation_layout,
)

register_envs()

ALL_IDS = (
    [dmc_env_id(task) for task in DMC_TASKS]
    + [dmc_env_id(task, "sparse") for task in DMC_SPARSE_TASKS]
    + [dmc_env_id(task, "pomdp") for task in DMC_POMDP_TASKS]
)
EXPECTED_SIZES = {"cheetah-run": 17, "walker-run": 24, "humanoid-run": 67, "cartpole-swingup": 5, "reacher-easy": 6}


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    check_env(env, warn=False)
    obs, _ = env.reset(seed=0)
    assert isinstance(env.observation_space, gym.spaces.Box)
    assert env.observation_space.dtype == np.float32
    assert obs.dtype == np.float32
    assert obs.shape == env.observation_space.shape
    assert len(obs.shape) == 1
    task = gym.spec(env_id).kwargs["domain_task"]
    if task in EXPECTED_SIZES:
        assert obs.shape == (EXPECTED_SIZES[task],)
    obs, reward, *_ = env.step(env.action_space.sample())
    assert obs.dtype == np.float32 and isinstance(reward, float)
    env.close()


def test_flattening_matches_dm_control() -> None:
    env = gym.make("DMC-walker-run-v0")
    obs, _ = env.reset(seed=0)
    time_step_obs = env.unwrapped._env._task.get_observation(env.unwrapped._env.physics)
    layout = flat_observation_layout(env.unwrapped.observation_space)
    assert [key for key, _ in layout] == ["height", "orientations", "velocity"]
    expected = np.concatenate([np.ravel(time_step_obs[key]) for key, _ in layout]).astype(np.float32)
    np.testing.assert_allclose(obs, expected, rtol=1e-6)
    env.close()


@pytest.mark.parametrize("task", DMC_SPARSE_TASKS)
def test_sparse_reward(task: str) -> None:
    assert gym.spec(dmc_env_id(task, "sparse")).kwargs["sparse_threshold"] == DEFAULT_SPARSE_THRESHOLD
    n_steps = 60
    dense_env = gym.make(dmc_env_id(task))
    dense_env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(n_steps, *dense_env.action_space.shape))
    dense = np.array([dense_env.step(action)[1] for action in actions])
    # threshold between the observed dense rewards so that both cases happen
    threshold = float(np.median(dense))
    assert np.any(dense < threshold) and np.any(dense >= threshold)
    sparse_env = gym.make(dmc_env_id(task, "sparse"), sparse_threshold=threshold)
    sparse_obs, _ = sparse_env.reset(seed=0)
    dense_obs, _ = dense_env.reset(seed=0)
    np.testing.assert_array_equal(sparse_obs, dense_obs)
    for action, dense_reward in zip(actions, dense, strict=True):
        sparse_obs, sparse_reward, *_ = sparse_env.step(action)
        dense_obs, dense_reward_again, *_ = dense_env.step(action)
        # same trajectory
        np.testing.assert_array_equal(sparse_obs, dense_obs)
        assert dense_reward_again == dense_reward
        if dense_reward < threshold:
            assert sparse_reward == 0.0
        else:
            assert sparse_reward == pytest.approx(dense_reward)
    # default threshold: random actions almost never reach it
    default_env = gym.make(dmc_env_id(task, "sparse"))
    default_env.reset(seed=0)
    rewards = [default_env.step(action)[1] for action in actions]
    np.testing.assert_array_equal(np.array(rewards), np.where(dense >= DEFAULT_SPARSE_THRESHOLD, dense, 0.0))
    for env in (dense_env, sparse_env, default_env):
        env.close()


@pytest.mark.parametrize("task", ["cheetah-run", "walker-run", "humanoid-run"])
def test_pomdp_mask(task: str) -> None:
    pomdp_env = gym.make(dmc_env_id(task, "pomdp"))
    dense_env = gym.make(dmc_env_id(task))
    layout = flat_observation_layout(dense_env.unwrapped.observation_space)
    # the masked dims are the last entries of the dm_control "velocity" key
    assert layout[-1][0] == "velocity"
    obs, _ = pomdp_env.reset(seed=0)
    full_obs, _ = dense_env.reset(seed=0)
    for step in range(3):
        np.testing.assert_array_equal(obs[-3:], 0.0)
        np.testing.assert_array_equal(obs[:-3], full_obs[:-3])
        # velocities are not all 0 in the full observation
        if step > 0:
            assert np.all(full_obs[-3:] != 0.0)
        action = pomdp_env.action_space.sample()
        obs, *_ = pomdp_env.step(action)
        full_obs, *_ = dense_env.step(action)
    np.testing.assert_array_equal(pomdp_env.get_wrapper_attr("masked_indices"), np.arange(obs.shape[0] - 3, obs.shape[0]))
    pomdp_env.close()
    dense_env.close()


def test_pomdp_requires_velocity_last() -> None:
    from sb3_epr.wrappers.dmc import make_dmc_env

    # cartpole: the last 3 flat dims mix position and velocity
    with pytest.raises(ValueError, match="not velocities"):
        make_dmc_env("cartpole-swingup", pomdp=True)
