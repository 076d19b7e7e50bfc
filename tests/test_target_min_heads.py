"""target_min_heads=M: the TD target's minimum over M of the target heads, drawn at random (REDQ's in-target min)."""

import math

import gymnasium as gym
import pytest
import torch as th

from sb3_epr import EPR

# Q'_j of three heads on two rows: every subset of heads gives its own pair of row minima
NEXT_Q = th.tensor([[1.0, 2.0, 3.0], [6.0, 5.0, 4.0]])


def draws(model: EPR, n: int = 60) -> set[tuple[float, ...]]:
    return {tuple(model.target_minimum(NEXT_Q).flatten().tolist()) for _ in range(n)}


def test_every_head_by_default(small_kwargs) -> None:
    small_kwargs["policy_kwargs"].update(n_critics=3)
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    assert model.target_min_heads is None
    assert draws(model, 5) == {(1.0, 4.0)}  # the row minima over all three heads


@pytest.mark.parametrize(
    ("m", "expected"),
    [
        (1, {(1.0, 6.0), (2.0, 5.0), (3.0, 4.0)}),  # one head, the same one for every row of the batch
        (2, {(1.0, 5.0), (1.0, 4.0), (2.0, 4.0)}),  # heads {0, 1}, {0, 2}, {1, 2}
        (3, {(1.0, 4.0)}),
    ],
)
def test_the_minimum_runs_over_m_heads_drawn_at_random(small_kwargs, m: int, expected: set) -> None:
    small_kwargs["policy_kwargs"].update(n_critics=3)
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, target_min_heads=m, **small_kwargs)
    assert draws(model) == expected  # each subset is drawn (60 draws: a miss has probability < 1e-10)


def test_it_trains_and_a_saved_model_keeps_it(small_kwargs, tmp_path) -> None:
    small_kwargs["policy_kwargs"].update(n_critics=3, encoder_per_head=True)
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=2, seed=0, target_min_heads=2, **small_kwargs)
    model.learn(120)
    for key in ("train/critic_loss", "train/model_loss", "train/actor_loss"):
        assert math.isfinite(model.logger.name_to_value[key]), key
    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model", env=gym.make("PendulumNoVel-v1"), device="cpu")
    assert loaded.target_min_heads == 2 and loaded.critic.n_critics == 3


@pytest.mark.parametrize("m", [0, -1, 1.5, "2", True])
def test_a_bad_value_is_refused_before_anything_is_built(small_kwargs, m: object) -> None:
    with pytest.raises(ValueError, match=r"target_min_heads must be None .* or an integer >= 1"):
        EPR("MlpPolicy", "Pendulum-v1", target_min_heads=m, **small_kwargs)


def test_more_heads_than_the_critic_has_are_refused(small_kwargs) -> None:
    small_kwargs["policy_kwargs"].update(n_critics=2)
    with pytest.raises(ValueError, match="target_min_heads=3 is more than the policy's 2 critic heads"):
        EPR("MlpPolicy", "Pendulum-v1", target_min_heads=3, **small_kwargs)
