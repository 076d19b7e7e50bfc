import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

# Small sizes for every EPR built in the tests: a few hundred steps run in seconds on 2 cores
SMALL = dict(
    learning_starts=50,
    batch_size=32,
    embedding_dim=8,
    n_random_features=16,
    policy_kwargs=dict(net_arch=dict(pi=[16], f=[16], g=[16], qf=[16])),
)


@pytest.fixture
def small_kwargs():
    return {**SMALL, "policy_kwargs": {**SMALL["policy_kwargs"]}}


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
