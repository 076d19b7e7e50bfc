"""policy_kwargs=dict(random_feature_scale=s): the random directions of eq. 9 drawn as omega_i ~ N(0, s^2 I_d)."""

import math

import gymnasium as gym
import pytest
import torch as th
from torch.nn import functional as F

from sb3_epr import EPR


def test_the_scale_multiplies_the_seeded_directions(small_kwargs) -> None:
    paper = EPR("MlpPolicy", "PendulumNoVel-v1", seed=3, **small_kwargs)
    small_kwargs["policy_kwargs"].update(random_feature_scale=2.5)
    scaled = EPR("MlpPolicy", "PendulumNoVel-v1", seed=3, **small_kwargs)
    assert paper.policy.random_feature_scale == 1.0
    th.testing.assert_close(scaled.policy.random_directions, 2.5 * paper.policy.random_directions)


@pytest.mark.parametrize("scale", [0.5, 1.0])
def test_phi_estimates_the_scaled_gaussian_kernel(small_kwargs, scale: float) -> None:
    """With unit f~ and g~ and lambda = 0, E_omega[phi(f~) . phi(g~)] = exp(s^2 (1 + f~.g~) - 1): the moment
    generating function of omega^T (f~ + g~) ~ N(0, s^2 |f~ + g~|^2); s = 1 is the paper's exp(f~^T g~)."""
    small_kwargs.update(embedding_dim=4, n_random_features=16384)
    small_kwargs["policy_kwargs"].update(random_feature_scale=scale)
    policy = EPR("MlpPolicy", "PendulumNoVel-v1", seed=0, **small_kwargs).policy
    generator = th.Generator().manual_seed(1)
    f_unit = F.normalize(th.randn(64, 4, generator=generator), dim=-1)
    g_unit = F.normalize(th.randn(64, 4, generator=generator), dim=-1)
    estimate = (policy.random_features(f_unit) * policy.random_features(g_unit)).sum(dim=-1)
    kernel = th.exp(scale**2 * (1.0 + (f_unit * g_unit).sum(dim=-1)) - 1.0)
    relative_error = (estimate / kernel - 1.0).abs()
    assert relative_error.median() < 0.1 and relative_error.max() < 0.5, relative_error


def test_a_saved_model_keeps_its_scale_and_acts_alike(small_kwargs, tmp_path, act_alike) -> None:
    small_kwargs["policy_kwargs"].update(random_feature_scale=0.5)
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=2, seed=0, **small_kwargs)
    model.learn(120)
    for key in ("train/critic_loss", "train/model_loss", "train/actor_loss"):
        assert math.isfinite(model.logger.name_to_value[key]), key
    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model", env=gym.make("PendulumNoVel-v1"), device="cpu")
    assert loaded.policy.random_feature_scale == 0.5
    assert th.equal(loaded.policy.random_directions, model.policy.random_directions)
    act_alike(model, loaded, "PendulumNoVel-v1", 4, seed=1)


@pytest.mark.parametrize("scale", [0, -1.0, float("nan"), float("inf"), "2", True])
def test_a_bad_scale_is_refused_before_training(small_kwargs, scale: object) -> None:
    small_kwargs["policy_kwargs"].update(random_feature_scale=scale)
    with pytest.raises(ValueError, match="random_feature_scale must be a finite number > 0"):
        EPR("MlpPolicy", "PendulumNoVel-v1", **small_kwargs)
