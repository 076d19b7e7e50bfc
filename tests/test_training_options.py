"""Training options that change the update schedule, and a small learning-threshold test (SB3's test_identity)."""

import inspect

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.envs import IdentityEnvBox
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_epr import EPR

TINY = dict(learning_starts=32, gradient_steps=1, batch_size=16, embedding_dim=8, n_random_features=16,
            policy_kwargs=dict(net_arch=dict(pi=[16], f=[16], g=[16], qf=[8])))


def adam_steps(optimizer: th.optim.Optimizer) -> int:
    return int(next(iter(optimizer.state.values()))["step"])


def test_representation_updates_step_f_and_g_more_often() -> None:
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, representation_updates=3, **TINY)
    model.learn(32 + 10)
    critic_steps = adam_steps(model.policy.critic_optimizer)
    assert critic_steps == model._n_updates == 10
    assert adam_steps(model.policy.model_optimizer) == 3 * critic_steps  # 2 extra eq. 18 steps per update


def test_target_update_interval_holds_the_target_heads() -> None:
    """As in SAC, the interval counts the gradient steps of one train() call (here 4 per call, every 4 env steps)."""

    def heads_equal(model: EPR) -> bool:
        pairs = zip(model.critic.parameters(), model.critic_target.parameters(), strict=True)
        return all(th.equal(a, b) for a, b in pairs)

    schedule = dict(tau=1.0, train_freq=4, gradient_steps=4)
    every = EPR("MlpPolicy", "Pendulum-v1", seed=0, target_update_interval=1, **{**TINY, **schedule})
    every.learn(32 + 8)
    assert every._n_updates == 8 and heads_equal(every)  # tau = 1: the targets are the heads after each update
    held = EPR("MlpPolicy", "Pendulum-v1", seed=0, target_update_interval=2, **{**TINY, **schedule})
    held.learn(32 + 8)
    assert held._n_updates == 8 and not heads_equal(held)  # copied after steps 0 and 2 of a call, not after 3


def test_use_sde_trains() -> None:
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=2, seed=0, use_sde=True, sde_sample_freq=4, **TINY)
    before = [p.clone() for p in model.actor.parameters()]
    model.learn(32 + 20)
    assert any(not th.equal(a, b) for a, b in zip(before, model.actor.parameters(), strict=True))
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


def test_learns_the_identity_box() -> None:
    """SB3's test_identity for continuous actions: reward 1 per step for an action within eps of the observation."""
    env = IdentityEnvBox(eps=0.5, ep_length=10)
    model = EPR("MlpPolicy", env, gamma=0.5, seed=1, learning_starts=200, batch_size=64, embedding_dim=16,
                n_random_features=64, policy_kwargs=dict(net_arch=dict(pi=[64], f=[64], g=[64], qf=[32])))
    model.learn(2500)
    mean, _ = evaluate_policy(model, IdentityEnvBox(eps=0.5, ep_length=10), n_eval_episodes=20)
    assert mean >= 9.0, mean  # 10 is every step right; a random policy gets about 2.5


def test_two_gradient_steps_per_env_step_by_default_and_saved_models_keep_their_own(small_kwargs, tmp_path):
    """EPR's default takes two updates per env step; a model saved with another number keeps it, and its actions."""
    assert inspect.signature(EPR.__init__).parameters["gradient_steps"].default == 2
    sizes = {key: value for key, value in small_kwargs.items() if key != "gradient_steps"}  # the default's ratio
    obs = np.random.RandomState(0).randn(4, 3).astype(np.float32)
    updates, actions = {}, {}
    for name, extra in (("default", {}), ("one_step", {"gradient_steps": 1})):
        model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **extra, **sizes)
        model.learn(sizes["learning_starts"] + 10)
        assert model.gradient_steps == (1 if extra else 2)
        updates[name] = model.num_updates
        actions[name] = model.predict(obs, deterministic=True)[0]
        model.save(tmp_path / name)
        model.save_replay_buffer(tmp_path / f"{name}_buffer")
    assert updates["default"] == 2 * updates["one_step"] > 0
    for name, gradient_steps in (("default", 2), ("one_step", 1)):
        loaded = EPR.load(tmp_path / name, env=gym.make("Pendulum-v1"))
        loaded.load_replay_buffer(tmp_path / f"{name}_buffer")
        assert loaded.gradient_steps == gradient_steps
        np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions[name])
        loaded.learn(5, reset_num_timesteps=False)  # training goes on at the file's own ratio
        assert loaded.num_updates == updates[name] + 5 * gradient_steps


def test_each_model_keeps_the_policy_defaults_it_was_built_with(small_kwargs, tmp_path, monkeypatch):
    """A change of EPR's policy defaults applies to new models; saved models keep their architecture and actions."""
    import sb3_epr.epr.epr as epr_module

    monkeypatch.setattr(epr_module, "DEFAULT_POLICY_KWARGS", {})
    # a model built with another gradient scale than today's default (1.0) keeps it
    before = EPR("MlpPolicy", "Pendulum-v1", seed=0, critic_encoder_grad_scale=0.1, **small_kwargs)
    before.learn(small_kwargs["learning_starts"] + 5)
    before.save(tmp_path / "before")
    # as a file older than these fields: the TD gradient into f was then always in full
    before.save(tmp_path / "without_field", exclude=["default_policy_kwargs", "critic_encoder_grad_scale"])
    obs = np.random.RandomState(0).randn(4, 3).astype(np.float32)
    actions, _ = before.predict(obs, deterministic=True)

    monkeypatch.setattr(epr_module, "DEFAULT_POLICY_KWARGS", {"encoder_per_head": True})
    for name in ("before", "without_field"):
        loaded = EPR.load(tmp_path / name)
        assert not loaded.policy.encoder_per_head
        assert loaded.critic_encoder_grad_scale == (1.0 if name == "without_field" else 0.1)
        np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    after = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    assert after.policy.encoder_per_head and "encoder_per_head" not in after.policy_kwargs
    after.save(tmp_path / "after")
    assert EPR.load(tmp_path / "after").policy.encoder_per_head
    # The user's policy_kwargs win over the defaults; the bonus keeps one f (Sigma is built on one phi)
    kwargs = {**small_kwargs, "policy_kwargs": {**small_kwargs["policy_kwargs"], "encoder_per_head": False}}
    assert not EPR("MlpPolicy", "Pendulum-v1", **kwargs).policy.encoder_per_head
    assert not EPR("MlpPolicy", "Pendulum-v1", bonus_coef=1.0, **small_kwargs).policy.encoder_per_head
