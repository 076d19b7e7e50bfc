import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

# Small sizes for every EPR built in the tests: a few hundred steps run in seconds on 2 cores. One gradient step per
# env step (EPR's default is two) halves the tests' updates; test_training_options checks the default's two
SMALL = dict(
    learning_starts=50,
    gradient_steps=1,
    batch_size=32,
    embedding_dim=8,
    n_random_features=16,
    policy_kwargs=dict(net_arch=dict(pi=[16], f=[16], g=[16], qf=[16])),
)


@pytest.fixture
def small_kwargs():
    return {**SMALL, "policy_kwargs": {**SMALL["policy_kwargs"]}}


def _act_alike(model_a, model_b, env_id: str, n_steps: int, seed: int = 0):
    """Step ``env_id`` with ``model_a``'s deterministic actions and check that ``model_b`` acts the same at every
    step, both keeping their windows with ``predict(state=...)``; returns ``model_a``'s last state and the
    observation after its last action."""
    import gymnasium as gym
    import numpy as np

    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    state_a = state_b = None
    for t in range(n_steps):
        start = np.array([t == 0])
        action_a, state_a = model_a.predict(obs, state=state_a, episode_start=start, deterministic=True)
        action_b, state_b = model_b.predict(obs, state=state_b, episode_start=start, deterministic=True)
        np.testing.assert_array_equal(action_a, action_b)
        assert env.action_space.contains(action_a)
        obs, *_ = env.step(action_a)
    return state_a, obs


@pytest.fixture
def act_alike():
    """:func:`_act_alike`: two models act the same on a real env, step by step."""
    return _act_alike


def pytest_configure(config):
    # two xdist workers on two cores: one torch thread each
    import torch

    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _free_render_contexts():
    """Free the OpenGL contexts of the test's envs before the next test: MuJoCo's EGL ``free()`` releases the
    thread's current context, so a viewer garbage-collected in the middle of another test would blank its frames."""
    yield
    import gc

    gc.collect()
