"""The elliptical bonus (eq. 19), the callback that drives it, and the named steps of train() that read it."""

import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_epr import EPR
from sb3_epr.common.bonus import BonusSettings, ConfidenceBonusCallback, EllipticalBonus
from sb3_epr.common.update_steps import EagerSteps
from sb3_epr.epr.losses import soft_actor_loss, soft_q_loss, soft_td_target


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
    assert bonus.data_matrix.dtype == th.float64 and bonus.factor.dtype == solve_dtype


def test_bonus_shrinks_along_seen_directions_only():
    n = 16
    bonus = EllipticalBonus(n, ridge=1.0, solve_dtype=th.float64)
    seen, unseen = th.zeros(1, n, dtype=th.float64), th.zeros(1, n, dtype=th.float64)
    seen[0, 0], unseen[0, 1] = 1.0, 1.0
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


def test_bad_bonus_arguments_raise_before_training():
    with pytest.raises(ValueError, match=r"bonus_ridge.*lambda_b"):
        EPR("MlpPolicy", "Pendulum-v1", bonus_ridge=-1.0)
    with pytest.raises(ValueError, match="lambda_b"):
        EllipticalBonus(8, ridge=0.0)
    with pytest.raises(ValueError, match="bonus_coef"):
        EPR("MlpPolicy", "Pendulum-v1", bonus_coef=float("nan"))
    with pytest.raises(ValueError, match="bonus_sigma_mode"):
        EPR("MlpPolicy", "Pendulum-v1", bonus_sigma_mode="sometimes")
    with pytest.raises(ValueError, match="bonus_refresh_interval"):
        ConfidenceBonusCallback(refresh_interval=0)
    with pytest.raises(ValueError, match="bonus_schedule"):
        BonusSettings(schedule="sometimes")


def test_a_bonus_on_a_model_with_an_f_per_head_is_refused_before_training(small_kwargs):
    """EPR's default f per head (bonus_coef = 0) has a phi per head: a bonus callback is refused at the start."""
    donor = EPR("MlpPolicy", "Pendulum-v1", seed=1, **small_kwargs)
    donor.learn(40)  # 40 random transitions for the offline run
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    assert model.policy.encoder_per_head
    for run in (lambda cb: model.learn(100, callback=cb),
                lambda cb: model.learn_offline(donor.replay_buffer, 10, callback=cb)):
        with pytest.raises(ValueError, match=r"needs one phi.*bonus_coef > 0.*encoder_per_head=False"):
            run(ConfidenceBonusCallback(bonus_coef=1.0))
        assert model.num_timesteps == 0 and model.num_updates == 0
    model.learn(60, callback=ConfidenceBonusCallback(bonus_coef=0.0))  # beta = 0: nothing to build, it trains
    assert model.num_updates > 0


def _trained(small_kwargs, **kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **{**small_kwargs, "learning_starts": 100}, **kwargs)
    model.learn(150)
    return model


def _batch_and_windows(model, seed=3):
    np.random.seed(seed)
    data = model.sample_batch(model.batch_size)
    with th.no_grad():
        history, next_history = model.encode_windows(data)
    return data, history, next_history


@pytest.mark.parametrize("mode", ["none", "optimistic", "pessimistic"])
def test_td_target_by_hand_in_each_mode(small_kwargs, mode):
    """none: y = r + g V'; UCB: y = r + beta b(x_t, a_t) + g V'; LCB: y = r + g (V' - beta b(x', a'))."""
    beta, ent_coef = 2.5, th.tensor(0.1)
    model = _trained(small_kwargs, bonus_coef=beta)
    gamma = model.gamma
    policy, bonus = model.policy, model.elliptical_bonus
    assert bonus is not None and bonus.is_refreshed
    # Sigma over every stored transition with the current target f, checked against numpy in float64
    chunks, weight = model.bonus_features_of_buffer(10**6)
    bonus.rebuild(chunks, weight=weight)
    stored_phi = th.cat(chunks).double().numpy()
    assert weight == 1.0 and len(stored_phi) == model.replay_buffer.stored_size() == 150
    data, history, next_history = _batch_and_windows(model)
    with th.no_grad():
        phi_target = policy.phi(history, data.actions, target=True)
        th.manual_seed(11)
        target = model.td_target(data, next_history, ent_coef, phi_target, mode, beta).numpy()[:, 0]
        th.manual_seed(11)  # the same a' ~ pi(. | x_{t+1})
        next_actions, next_log_prob = model.actor.action_log_prob(policy.actor_input(next_history))
        next_q = policy.q_values(next_history, next_actions, target_encoder=True, target_critic=True).min(dim=1).values
        phi_next = policy.phi(next_history, next_actions, target=True).double().numpy()
    rewards, not_done = data.rewards.numpy()[:, 0], 1 - data.dones.numpy()[:, 0]
    next_v = next_q.numpy() - 0.1 * next_log_prob.numpy()
    bonus_t = numpy_bonus(stored_phi, model.bonus_ridge, phi_target.double().numpy())
    bonus_next = numpy_bonus(stored_phi, model.bonus_ridge, phi_next)
    if mode == "none":
        expected = rewards + not_done * gamma * next_v
    elif mode == "optimistic":
        expected = rewards + beta * bonus_t + not_done * gamma * next_v
    else:
        expected = rewards + not_done * gamma * (next_v - beta * bonus_next)
    np.testing.assert_allclose(target, expected, rtol=1e-4, atol=1e-4)
    plain = rewards + not_done * gamma * next_v
    if mode != "none":  # the bonus makes a visible difference, with the mode's sign
        difference = (target - plain).mean()
        assert (difference > 1e-3) if mode == "optimistic" else (difference < -1e-3)


def test_actor_gradient_under_the_lcb_carries_minus_beta_grad_b(small_kwargs):
    beta = 3.0
    model = _trained(small_kwargs, bonus_coef=beta)
    policy, bonus = model.policy, model.elliptical_bonus
    assert bonus is not None
    _, history, _ = _batch_and_windows(model)
    log_prob = th.full((len(history), 1), -0.5)
    ent_coef = th.tensor(0.2)
    model.policy.zero_grad(set_to_none=True)

    def gradient(mode):
        actions = (th.rand(len(history), 1, generator=th.Generator().manual_seed(5)) * 2 - 1).requires_grad_(True)
        model.actor_loss(EagerSteps({}), history, actions, log_prob, ent_coef, mode, beta).backward()
        return actions.grad

    actions = (th.rand(len(history), 1, generator=th.Generator().manual_seed(5)) * 2 - 1).requires_grad_(True)
    mean_bonus = bonus(policy.phi(history.detach(), actions, target=True), differentiable=True).mean()
    (grad_b,) = th.autograd.grad(mean_bonus, actions)
    plain, pessimistic = gradient("none"), gradient("pessimistic")
    # d/da of mean(alpha log pi - (Q - beta b)) = d/da mean(-Q) + beta db/da: the ascent direction carries -beta db/da
    th.testing.assert_close(pessimistic - plain, beta * grad_b, rtol=1e-4, atol=1e-7)
    assert grad_b.abs().max() > 0
    th.testing.assert_close(gradient("optimistic"), plain)  # UCB acts on the reward only, not on the actor
    # the critic and the encoders got no gradient from the actor loss
    frozen = [*model.critic.parameters(), *policy.history_encoder.parameters(), *policy.history_encoder_target.parameters()]
    assert all(p.grad is None for p in frozen)


def test_soft_losses_equal_the_sac_formulas_on_known_tensors():
    current_q = th.tensor([[1.0, 2.0], [0.0, -1.0], [3.0, 3.0]])
    target_q = th.tensor([[1.5], [0.0], [2.0]])
    # 1/2 sum_j mean_b (Q_j - y)^2: head 0: (0.25 + 0 + 1) / 3, head 1: (0.25 + 1 + 1) / 3
    assert float(soft_q_loss(current_q, target_q)) == pytest.approx(0.5 * (1.25 / 3 + 2.25 / 3))
    rewards, dones = th.tensor([[1.0], [2.0]]), th.tensor([[0.0], [1.0]])
    next_q, next_log_prob = th.tensor([[10.0], [10.0]]), th.tensor([[-1.0], [-1.0]])
    target = soft_td_target(rewards, dones, next_q, next_log_prob, th.tensor(0.5), 0.9)
    th.testing.assert_close(target, th.tensor([[1.0 + 0.9 * 10.5], [2.0]]))
    log_prob, q_pi = th.tensor([[-1.0], [1.0]]), th.tensor([[2.0], [4.0]])
    assert float(soft_actor_loss(log_prob, q_pi, th.tensor(0.5))) == pytest.approx(((-0.5 - 2.0) + (0.5 - 4.0)) / 2)
    with pytest.raises(ValueError, match=r"\(B, 1\)"):
        soft_td_target(rewards.reshape(-1), dones, next_q, next_log_prob, th.tensor(0.5), 0.9)
    with pytest.raises(ValueError, match="n_critics"):
        soft_q_loss(current_q, target_q.reshape(-1))


def test_train_fits_the_critic_on_the_td_target(small_kwargs):
    """One train() call logs soft_q_loss(Q(phi), td_target) on the batch it samples, reproduced from the seeds."""
    model = _trained(small_kwargs, ent_coef=0.1)
    policy = model.policy
    np.random.seed(7)
    th.manual_seed(7)
    data = model.sample_batch(model.batch_size)
    with th.no_grad():
        history, next_history = model.encode_windows(data)
        model.actor.action_log_prob(policy.actor_input(history))  # a ~ pi(x_t) comes first in train()
        target = model.td_target(data, next_history, th.tensor(0.1), None, "none", 0.0)
        expected = float(soft_q_loss(model.critic(policy.phi(history, data.actions)), target))
    np.random.seed(7)
    th.manual_seed(7)
    model.train(gradient_steps=1, batch_size=model.batch_size)
    assert model.logger.name_to_value["train/critic_loss"] == pytest.approx(expected, rel=1e-5)


def test_zero_bonus_coef_adds_nothing_and_builds_no_sigma(small_kwargs):
    model = _trained(small_kwargs)
    assert model.elliptical_bonus is None and model.bonus_state.active_mode == "none"
    assert "train/bonus_mean" not in model.logger.name_to_value
    with_bonus = _trained(small_kwargs, bonus_coef=1.0)
    assert with_bonus.elliptical_bonus is not None and with_bonus.elliptical_bonus.n_factorizations >= 1
    assert with_bonus.logger.name_to_value["train/bonus_mean"] > 0


class _ModeRecorder(BaseCallback):
    def __init__(self):
        super().__init__()
        self.modes = set()

    def _on_step(self) -> bool:
        self.modes.add((self.model.bonus_state.mode, self.model.bonus_state.active_mode))
        return True


def test_learn_is_optimistic_and_the_mode_ends_with_the_run(small_kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, bonus_coef=1.0, **small_kwargs)
    recorder = _ModeRecorder()
    model.learn(120, callback=recorder)
    assert ("optimistic", "optimistic") in recorder.modes
    assert {mode for mode, _ in recorder.modes} == {"optimistic"}
    assert model.bonus_state.mode == "none" and model.bonus_state.active_mode == "none"


def test_user_callback_replaces_the_automatic_one_and_schedule_decays(small_kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, bonus_coef=4.0, **small_kwargs)
    betas = []

    class Record(ConfidenceBonusCallback):
        def _on_step(self) -> bool:
            result = super()._on_step()
            betas.append(self.beta)
            return result

    recorder = Record(schedule="linear", refresh_interval=10, sigma_mode="decay", decay=0.9)
    model.learn(200, callback=recorder)
    assert betas[0] == pytest.approx(4.0, rel=0.02) and betas[-1] < 0.1 and np.all(np.diff(betas) <= 1e-12)
    assert recorder.n_rebuilds >= 1 and recorder.bonus is model.elliptical_bonus
    # the user's settings, not the automatic callback's, drove Sigma
    assert model.elliptical_bonus is not None and model.elliptical_bonus.replay_decay == 0.9
    assert model.bonus_state.beta == pytest.approx(betas[-1])


def test_sigma_survives_save_load_exactly(small_kwargs, tmp_path):
    model = _trained(small_kwargs, bonus_coef=1.0)
    bonus = model.elliptical_bonus
    assert bonus is not None and bonus.is_refreshed
    data, history, _ = _batch_and_windows(model)
    with th.no_grad():
        phi = model.policy.phi(history, data.actions, target=True)
        before = bonus(phi)
    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model", env=gym.make("Pendulum-v1"), device="cpu")
    loaded_bonus = loaded.elliptical_bonus
    assert loaded_bonus is not None and loaded_bonus.n_factorizations == 0  # nothing was rebuilt
    th.testing.assert_close(loaded_bonus.sigma, bonus.sigma, rtol=0, atol=0)
    th.testing.assert_close(loaded_bonus(phi), before, rtol=0, atol=0)
    assert int(loaded_bonus.last_refresh) == int(bonus.last_refresh) and loaded_bonus.ridge == bonus.ridge
    model.save_replay_buffer(tmp_path / "buffer")
    loaded.load_replay_buffer(tmp_path / "buffer")
    loaded.learn(60, reset_num_timesteps=False)
    assert np.isfinite(loaded.logger.name_to_value["train/bonus_mean"])


def test_model_without_bonus_saves_no_sigma_and_loads_as_before(small_kwargs, tmp_path):
    model = _trained(small_kwargs)
    model.save(tmp_path / "plain")
    with zipfile.ZipFile(tmp_path / "plain.zip") as archive:
        assert not any("bonus" in name for name in archive.namelist())
    loaded = EPR.load(tmp_path / "plain", env=gym.make("Pendulum-v1"), device="cpu")
    assert loaded.elliptical_bonus is None
    obs = np.zeros((1, 3), dtype=np.float32)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
