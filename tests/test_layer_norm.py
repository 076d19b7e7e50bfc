"""policy_kwargs=dict(layer_norm=True): LayerNorm in f, g and the critic heads; the default is unchanged."""

import pytest
import torch as th
from torch import nn

from sb3_epr import EPR
from sb3_epr.epr.policies import RandomFeatureCritic

SMALL = dict(learning_starts=32, gradient_steps=1, batch_size=16, embedding_dim=8, n_random_features=16)
ARCH = dict(net_arch=dict(pi=[16], f=[16, 16], g=[16], qf=[8]))


def test_layer_norm_in_f_g_and_the_heads(tmp_path) -> None:
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=2, seed=0, policy_kwargs=dict(**ARCH, layer_norm=True),
                **SMALL)
    policy = model.policy
    f_norms = [m for m in policy.history_encoder.modules() if isinstance(m, nn.LayerNorm)]
    g_norms = [m for m in policy.observation_encoder.modules() if isinstance(m, nn.LayerNorm)]
    # three critic heads with an f each (EPR's default): two hidden layers in each of f_1, f_2 and f_3
    assert [m.normalized_shape for m in f_norms] == [(16,)] * 6 and len(g_norms) == 1
    assert not any(isinstance(m, nn.LayerNorm) for m in policy.actor.modules())
    model.learn(80)
    model.save(tmp_path / "ln")
    loaded = EPR.load(tmp_path / "ln")
    assert loaded.policy.layer_norm and loaded.critic.layer_norm
    for name, tensor in model.policy.state_dict().items():
        assert th.equal(tensor, loaded.policy.state_dict()[name]), name


def test_default_has_no_norm_parameters() -> None:
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, policy_kwargs=ARCH, **SMALL)
    assert not model.policy.layer_norm
    assert not any(isinstance(m, nn.LayerNorm) for m in model.policy.modules())
    assert not any("norm" in name for name in model.policy.state_dict())


def test_critic_heads_normalise_each_head() -> None:
    critic = RandomFeatureCritic(n_features=12, hidden_dim=6, n_critics=3, activation_fn=nn.Identity, layer_norm=True)
    with th.no_grad():
        critic.linear.weight.zero_()
        critic.linear.bias.zero_()
        critic.out_weight.fill_(1.0)  # Q_j = sum of head j's normalised units = 0 for every head
        critic.hidden.weight.normal_()
    q = critic(th.rand(5, 12) * 100)
    assert q.shape == (5, 3)
    assert th.allclose(q, th.zeros_like(q), atol=1e-4)
    with pytest.raises(TypeError, match="layer_norm"):
        EPR("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(layer_norm="yes"))
