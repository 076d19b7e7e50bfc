"""policy_kwargs=dict(encoder_per_head=True): each critic head reads phi from its own f."""

import pytest
import torch as th

from sb3_epr import EPR
from sb3_epr.epr.losses import energy_contrastive_loss
from sb3_epr.epr.policies import RandomFeatureCritic, random_features

SMALL = dict(learning_starts=32, gradient_steps=1, batch_size=16, embedding_dim=8, n_random_features=16)
ARCH = dict(net_arch=dict(pi=[16], f=[16], g=[16], qf=[8]))


def test_each_head_reads_its_own_f(tmp_path) -> None:
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=2, seed=0,
                policy_kwargs=dict(**ARCH, encoder_per_head=True, n_critics=2), **SMALL)
    policy = model.policy
    history = th.randn(5, policy.history_dim)
    actions = th.rand(5, 1) * 2 - 1
    f_normalized = policy.embed_history(history, actions)
    assert f_normalized.shape == (5, 2, 8)
    assert th.allclose(f_normalized.norm(dim=-1), th.ones(5, 2))
    assert not th.allclose(f_normalized[:, 0], f_normalized[:, 1])  # two networks, two initialisations
    q = policy.q_values(history, actions)
    # head j = the shared-phi critic applied to f_j's phi, column j
    for j in range(2):
        q_j = policy.critic(policy.random_features(f_normalized[:, j]))[:, j]
        assert th.allclose(q[:, j], q_j, atol=1e-5)
    model.learn(100)
    values = model.diagnose()
    assert values["q_head_gap"] > 0 and 0 <= values["contrastive_accuracy"] <= 1
    # with two heads, the mean minus the minimum is half their distance
    assert values["q_min_gap"] == pytest.approx(values["q_head_gap"] / 2, rel=1e-4)
    model.save(tmp_path / "per_head")
    loaded = EPR.load(tmp_path / "per_head")
    assert loaded.policy.encoder_per_head
    for name, tensor in model.policy.state_dict().items():
        assert th.equal(tensor, loaded.policy.state_dict()[name]), name


def test_three_heads_each_with_its_own_f(tmp_path) -> None:
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=2, seed=0,
                policy_kwargs=dict(**ARCH, n_critics=3), **SMALL)
    assert model.policy.encoder_per_head and model.policy.n_critics == 3
    history = th.randn(5, model.policy.history_dim)
    actions = th.rand(5, 1) * 2 - 1
    assert model.policy.embed_history(history, actions).shape == (5, 3, 8)
    assert model.policy.q_values(history, actions).shape == (5, 3)
    model.learn(100)
    values = model.diagnose()
    assert values["q_min_gap"] > 0
    model.save(tmp_path / "three_heads")
    loaded = EPR.load(tmp_path / "three_heads")
    assert loaded.policy.n_critics == 3
    assert th.equal(loaded.policy.q_values(history, actions), model.policy.q_values(history, actions))


def test_per_head_losses_are_the_sum_of_each_heads() -> None:
    f = th.nn.functional.normalize(th.randn(6, 2, 4), dim=-1)
    g = th.randn(6, 4)
    each = [energy_contrastive_loss(f[:, j], g, g, 0.1, 0.5) for j in range(2)]
    assert energy_contrastive_loss(f, g, g, 0.1, 0.5) == pytest.approx(float(sum(each)), rel=1e-6)
    omega = th.randn(16, 4)
    assert th.allclose(random_features(f, omega, 0.1)[:, 1], random_features(f[:, 1], omega, 0.1))
    critic = RandomFeatureCritic(16, 8, n_critics=2)
    phi = random_features(f, omega, 0.1)
    assert critic(phi).shape == (6, 2)


def test_per_head_refuses_the_bonus_and_non_bools() -> None:
    with pytest.raises(ValueError, match="encoder_per_head"):
        EPR("MlpPolicy", "Pendulum-v1", bonus_coef=1.0, policy_kwargs=dict(encoder_per_head=True))
    with pytest.raises(TypeError, match="encoder_per_head"):
        EPR("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(encoder_per_head=1))
