"""The elliptical bonus (eq. 19) and the callback that attaches it to EPR."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_epr import EPR
from sb3_epr.common import bonus as bonus_module
from sb3_epr.common.bonus import EllipticalBonus, OptimismBonusCallback, find_bonus_callback


def numpy_bonus(phi_data: np.ndarray, ridge: float, phi: np.ndarray) -> np.ndarray:
    sigma = ridge * np.eye(phi_data.shape[1]) + phi_data.T @ phi_data
    return np.sqrt(np.einsum("bi,ij,bj->b", phi, np.linalg.inv(sigma), phi))


@pytest.mark.parametrize("solve_dtype, rtol", [(th.float64, 1e-10), (th.float32, 1e-4)])
def test_bonus_equals_numpy_float64_reference(solve_dtype, rtol):
    rng = np.random.default_rng(0)
    phi_data = rng.exponential(size=(300, 24))
    phi = rng.exponential(size=(17, 24))
    bonus = EllipticalBonus(24, ridge=0.5, solve_dtype=solve_dtype)
    bonus.add(th.as_tensor(phi_data[:100], dtype=th.float32))
    bonus.add(th.as_tensor(phi_data[100:]))
    bonus.refresh()
    seen = np.concatenate([phi_data[:100].astype(np.float32).astype(np.float64), phi_data[100:]])
    expected = numpy_bonus(seen, 0.5, phi)
    np.testing.assert_allclose(bonus(th.as_tensor(phi)).numpy(), expected, rtol=rtol)
    assert bonus.data_matrix.dtype == th.float64 and bonus.factor is not None and bonus.factor.dtype == solve_dtype


def test_bonus_shrinks_along_seen_directions_only():
    n = 16
    bonus = EllipticalBonus(n, ridge=1.0, solve_dtype=th.float64)
    seen, unseen = th.zeros(1, n, dtype=th.float64), th.zeros(1, n, dtype=th.float64)
    seen[0, 0], unseen[0, 1] = 1.0, 1.0
    bonus.refresh()
    before_seen, before_unseen = float(bonus(seen)), float(bonus(unseen))
    assert before_seen == pytest.approx(1.0) and before_unseen == pytest.approx(1.0)  # Sigma = I: b = ||phi||
    previous = before_seen
    for _ in range(5):
        bonus.add(seen.repeat(20, 1))
        bonus.refresh()
        now = float(bonus(seen))
        assert now < previous
        previous = now
        assert float(bonus(unseen)) == pytest.approx(before_unseen)  # nothing seen along e_1
    assert previous == pytest.approx(1.0 / np.sqrt(1.0 + 100.0))


def test_bonus_finite_at_n1024_with_nearly_collinear_features():
    n = 1024
    generator = th.Generator().manual_seed(0)
    base = th.rand(1, n, generator=generator)
    phi = base + 1e-7 * th.randn(4096, n, generator=generator)  # rank ~ 1 up to float32 round-off
    bonus = EllipticalBonus(n, ridge=1e-6)
    bonus.add(phi)
    bonus.refresh()
    values = bonus(th.cat([phi[:64], th.rand(64, n, generator=generator)]))
    assert th.isfinite(values).all() and (values > 0).all()
    # seen direction: tiny bonus; random new directions: much larger
    assert values[:64].max() < 0.1 * values[64:].min()


def test_negative_ridge_raises_before_training():
    with pytest.raises(ValueError, match=r"bonus_ridge.*lambda_b"):
        EPR("MlpPolicy", "Pendulum-v1", bonus_ridge=-1.0)
    with pytest.raises(ValueError, match="lambda_b"):
        EllipticalBonus(8, ridge=0.0)
    with pytest.raises(ValueError, match="bonus_coef"):
        EPR("MlpPolicy", "Pendulum-v1", bonus_coef=float("nan"))
    with pytest.raises(ValueError, match="bonus_sigma_mode"):
        EPR("MlpPolicy", "Pendulum-v1", bonus_sigma_mode="sometimes")
    with pytest.raises(ValueError, match="bonus_refresh_interval"):
        OptimismBonusCallback(refresh_interval=0)


def _attached_model(small_kwargs, pessimistic=None, **kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **{**small_kwargs, "learning_starts": 100}, **kwargs)
    model.learn(150)  # fills the buffer, the callback is removed again at the end of learn()
    callback = OptimismBonusCallback(pessimistic=pessimistic)
    callback.init_callback(model)
    return model, callback


@pytest.mark.parametrize("lcb", [False, True], ids=["ucb", "lcb"])
def test_td_target_contains_r_plus_beta_b(small_kwargs, lcb):
    """UCB (learn): y = r + beta b(x_t, a_t) + gamma V'. LCB (learn_offline): y = r + gamma (V' - beta b(x', a'))."""
    beta = 2.5
    model, callback = _attached_model(small_kwargs, bonus_coef=beta, ent_coef=0.1, pessimistic=lcb)
    assert model.reward_bonus is not None and model.bonus_coef_value == (-beta if lcb else beta)
    assert (model.value_penalty is not None) == lcb
    policy = model.policy
    th.manual_seed(3)
    np.random.seed(3)
    data = model.replay_buffer.sample(model.batch_size)

    # Hand computation of eq. 19 on this batch: Sigma over every stored transition with the target f, in float64
    with th.no_grad():
        all_data = model.replay_buffer._get_samples(np.arange(model.replay_buffer.pos), env_indices=np.zeros(
            model.replay_buffer.pos, dtype=int))
        stored_phi = callback._phi_of_samples(all_data).double().numpy()
        phi = callback._phi_of_samples(data).double().numpy()
    expected_bonus = numpy_bonus(stored_phi, model.bonus_ridge, phi)

    # The TD target by hand (the actor noise for x_{t+1} is seeded the same way below)
    with th.no_grad():
        history = policy.history_features(data.observations, data.history_actions, data.history_mask)
        next_history = policy.history_features(data.next_observations, data.next_history_actions, data.next_history_mask)
        th.manual_seed(11)
        next_actions, next_log_prob = model.actor.action_log_prob(policy.actor_input(next_history))
        next_q = policy.q_values(next_history, next_actions, target_encoder=True, target_critic=True).min(dim=1).values
        next_v = next_q.numpy() - 0.1 * next_log_prob.numpy()
        phi_next = policy.phi(policy.embed_history(next_history, next_actions, target=True)).double().numpy()
    not_done = 1 - data.dones.numpy()[:, 0]
    if lcb:  # the pessimistic Q^ = Q - beta b at the next action
        next_bonus = numpy_bonus(stored_phi, model.bonus_ridge, phi_next)
        hand_target = data.rewards.numpy()[:, 0] + not_done * model.gamma * (next_v - beta * next_bonus)
        without_bonus = hand_target + not_done * model.gamma * beta * next_bonus
    else:  # the optimistic reward r + beta b
        hand_target = data.rewards.numpy()[:, 0] + beta * expected_bonus + not_done * model.gamma * next_v
        without_bonus = hand_target - beta * expected_bonus

    # train() on the very same batch: its critic loss against our hand target must be the one it logs
    model.replay_buffer.sample = lambda *args, **kwargs: data  # type: ignore[method-assign]
    original_action_log_prob = model.actor.action_log_prob
    calls = {"n": 0}

    def seeded(obs, **kw):
        calls["n"] += 1
        if calls["n"] == 2:  # the second call is the one for x_{t+1} (the first is the actor's a ~ pi(x_t))
            th.manual_seed(11)
        return original_action_log_prob(obs, **kw)

    model.actor.action_log_prob = seeded  # type: ignore[method-assign]
    with th.no_grad():
        current_q = model.critic(policy.phi(policy.embed_history(history, data.actions))).numpy()
    model.train(gradient_steps=1, batch_size=model.batch_size)
    logged = model.logger.name_to_value["train/critic_loss"]
    hand_loss = 0.5 * ((current_q - hand_target[:, None]) ** 2).mean(0).sum()
    assert logged == pytest.approx(hand_loss, rel=1e-4)
    no_bonus_loss = 0.5 * ((current_q - without_bonus[:, None]) ** 2).mean(0).sum()
    assert abs(no_bonus_loss - logged) > 1e-3 * abs(logged)  # the bonus makes a visible difference
    assert model.logger.name_to_value["train/bonus_mean"] == pytest.approx(expected_bonus.mean(), rel=1e-4)
    assert model.logger.name_to_value["train/bonus_max"] == pytest.approx(expected_bonus.max(), rel=1e-4)


def test_zero_bonus_coef_adds_nothing_and_builds_no_sigma(small_kwargs, monkeypatch):
    created = []
    original_init = EllipticalBonus.__init__

    def counting_init(self, *args, **kwargs):
        created.append(self)
        original_init(self, *args, **kwargs)

    monkeypatch.setattr(bonus_module.EllipticalBonus, "__init__", counting_init)
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    assert find_bonus_callback(model._init_callback(None)) is None
    model.learn(120)
    assert created == [] and model.reward_bonus is None
    assert "train/bonus_mean" not in model.logger.name_to_value
    # a non-zero coefficient, on the contrary, attaches the callback and builds Sigma
    model_b = EPR("MlpPolicy", "Pendulum-v1", seed=0, bonus_coef=1.0, **small_kwargs)
    assert isinstance(find_bonus_callback(model_b._init_callback(None)), OptimismBonusCallback)
    model_b.learn(120)
    assert len(created) == 2 and created[-1].n_factorizations >= 1
    assert model_b.logger.name_to_value["train/bonus_mean"] > 0


def test_user_callback_replaces_the_automatic_one_and_schedule_decays(small_kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, bonus_coef=4.0, **small_kwargs)
    mine = OptimismBonusCallback(schedule="linear", refresh_interval=10, sigma_mode="decay", decay=0.9)
    callback = model._init_callback([mine])
    assert find_bonus_callback(callback) is mine and len(callback.callbacks) == 1
    betas = []

    class Record(OptimismBonusCallback):
        def _on_step(self) -> bool:
            result = super()._on_step()
            betas.append(self.beta)
            return result

    recorder = Record(schedule="linear", refresh_interval=10)
    model.learn(200, callback=recorder)
    assert betas[0] == pytest.approx(4.0, rel=0.02) and betas[-1] < 0.1 and np.all(np.diff(betas) <= 1e-12)
    assert recorder.n_rebuilds >= 2  # refreshed every 10 updates over 150 updates


def test_sigma_is_rebuilt_after_save_load(small_kwargs, tmp_path):
    model, callback = _attached_model(small_kwargs, bonus_coef=1.0)
    callback.refresh()
    sigma = callback.bonus.sigma.clone()
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = EPR.load(tmp_path / "model", env=gym.make("Pendulum-v1"), device="cpu")
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.bonus_coef == 1.0 and loaded.reward_bonus is None  # nothing of Sigma in the file
    auto = find_bonus_callback(loaded._init_callback(None))
    assert auto is not None and auto.bonus is not None and auto._last_refresh is None
    auto.refresh()  # what the first update after load does
    th.testing.assert_close(auto.bonus.sigma, sigma)
    loaded.learn(60, reset_num_timesteps=False)
    assert np.isfinite(loaded.logger.name_to_value["train/bonus_mean"])
