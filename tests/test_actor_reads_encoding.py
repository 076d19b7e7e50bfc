"""policy_kwargs=dict(actor_reads_encoding=True): the actor reads f's action-free encoding of the window, detached."""

import gymnasium as gym
import pytest
import torch as th

from sb3_epr import EPR
from sb3_epr.common.history_encoders import history_steps, window_steps

SEQUENCE_ENCODERS = {"gru": dict(hidden_dim=8), "transformer": dict(model_dim=8, n_heads=2, n_layers=1, ff_dim=16)}


def test_history_steps_split_the_window_as_f_does():
    length, features, action_dim = 3, 2, 1
    flat = th.randn(4, 3 * 2 + 2 * 1 + 3 + 1)  # [x_t | a_t]
    steps, mask, _ = window_steps(flat, length, features, action_dim)
    steps_alone, mask_alone = history_steps(flat[:, :-1], length, features, action_dim)
    assert th.equal(steps, steps_alone) and th.equal(mask, mask_alone)
    with pytest.raises(ValueError, match=r"flat window of shape \(batch, 11\)"):
        history_steps(flat, length, features, action_dim)


@pytest.mark.parametrize("name", list(SEQUENCE_ENCODERS))
def test_the_actor_reads_f1s_encoding_without_training_f(small_kwargs, tmp_path, name, act_alike):
    small_kwargs["policy_kwargs"].update(
        history_encoder=name, history_encoder_kwargs=SEQUENCE_ENCODERS[name], actor_reads_encoding=True
    )
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=3, seed=0, **small_kwargs)
    policy = model.policy
    f_1, f_2, _ = policy.history_encoder.encoders  # EPR's default: three heads, an f each
    encoding_dim = SEQUENCE_ENCODERS[name].get("hidden_dim", SEQUENCE_ENCODERS[name].get("model_dim"))
    assert policy.actor.features_dim == policy.history_dim + encoding_dim
    history = th.randn(5, policy.history_dim)
    history[:, -3:] = 1.0  # every step of the window inside the episode

    def mean_actions() -> th.Tensor:
        with th.no_grad():
            return policy.actor(policy.actor_input(history), deterministic=True)

    before = mean_actions()
    with th.no_grad():  # f_2 is not what the actor reads
        for parameter in f_2.encoder.parameters():
            parameter.add_(1.0)
    assert th.equal(mean_actions(), before)
    with th.no_grad():  # f_1's sequence encoder is
        for parameter in f_1.encoder.parameters():
            parameter.add_(1.0)
    assert not th.allclose(mean_actions(), before)

    # the actor's loss reaches the actor only: the encoding is detached
    policy.actor.optimizer.zero_grad()
    for parameter in f_1.parameters():
        parameter.grad = None
    policy.actor(policy.actor_input(history), deterministic=True).sum().backward()
    assert all(parameter.grad is None for parameter in f_1.parameters())
    assert any(parameter.grad is not None for parameter in policy.actor.parameters())

    model.learn(150)
    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model", env=gym.make("PendulumNoVel-v1"), device="cpu")
    assert loaded.policy.actor_reads_encoding
    act_alike(model, loaded, "PendulumNoVel-v1", 4, seed=1)


def test_actor_reads_encoding_needs_a_sequence_encoder():
    with pytest.raises(ValueError, match="actor_reads_encoding=True needs f with a sequence encoder"):
        EPR("MlpPolicy", "PendulumNoVel-v1", policy_kwargs=dict(actor_reads_encoding=True))
    with pytest.raises(TypeError, match="actor_reads_encoding must be True or False"):
        EPR("MlpPolicy", "PendulumNoVel-v1", policy_kwargs=dict(history_encoder="gru", actor_reads_encoding=1))
