"""
SB3's algorithm-generic behaviours (its test_save_load, test_dict_env, test_cnn, test_vec_normalize, test_callbacks,
test_deterministic and test_sde), written for EPR: where SB3's tests use SAC, these use EPR, at tiny sizes.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import CheckpointCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_epr import EPR
from sb3_epr.common.buffers import HistoryReplayBuffer
from sb3_epr.epr.policies import EPRPolicy


class DiscreteObsEnv(gym.Env):
    """A tiny env with a Discrete (or a Dict with a Discrete key) observation and a Box action: a walk on 5 cells."""

    def __init__(self, as_dict: bool = False):
        self.as_dict = as_dict
        cell = spaces.Discrete(5)
        self.observation_space = (
            spaces.Dict({"cell": cell, "position": spaces.Box(-1, 1, (2,), np.float32)}) if as_dict else cell
        )
        self.action_space = spaces.Box(-1, 1, (1,), np.float32)
        self.cell, self.steps = 2, 0

    def _obs(self):
        if self.as_dict:
            return {"cell": self.cell, "position": np.array([self.cell / 4, -self.cell / 4], np.float32)}
        return self.cell

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.cell, self.steps = int(self.np_random.integers(5)), 0
        return self._obs(), {}

    def step(self, action):
        self.cell = int(np.clip(self.cell + np.sign(action[0]), 0, 4))
        self.steps += 1
        return self._obs(), float(self.cell == 4), self.cell == 4, self.steps >= 20, {}


def _pendulum(small_kwargs, **kwargs) -> EPR:
    return EPR("MlpPolicy", "Pendulum-v1", **{"seed": 0, **small_kwargs, **kwargs})


def _states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("as_dict", [False, True])
def test_discrete_observations_with_two_envs(small_kwargs, as_dict):
    env = DummyVecEnv([lambda: DiscreteObsEnv(as_dict), lambda: DiscreteObsEnv(as_dict)])
    policy = "MultiInputPolicy" if as_dict else "MlpPolicy"
    model = EPR(policy, env, history_length=3, seed=0, **{**small_kwargs, "learning_starts": 20})
    model.learn(60)
    assert model.num_updates > 0
    obs = env.reset()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (2, 1)
    actions, _ = model.predict(obs, state=state, episode_start=np.zeros(2, bool), deterministic=True)
    assert actions.shape == (2, 1)


def test_load_accepts_the_policy_kwargs_the_model_was_built_with(small_kwargs, tmp_path):
    policy_kwargs = dict(net_arch=dict(pi=[16], f=[16], g=[16], qf=[16]))
    model = EPR("MlpPolicy", "Pendulum-v1", **{**small_kwargs, "policy_kwargs": policy_kwargs})
    assert model.policy_kwargs == {**policy_kwargs, "use_sde": False}  # only the user's (SB3 adds use_sde, as for SAC)
    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model", policy_kwargs=policy_kwargs)
    assert loaded.policy.history_length == model.history_length  # the algorithm's own arguments still reach it
    assert loaded.policy.embedding_dim == small_kwargs["embedding_dim"]
    with pytest.raises(ValueError, match="policy kwargs do not equal"):
        EPR.load(tmp_path / "model", policy_kwargs=dict(net_arch=dict(pi=[32])))


@pytest.mark.parametrize("history_length", [1, 3])
def test_policy_only_save_load_and_predict(small_kwargs, tmp_path, history_length):
    model = _pendulum(small_kwargs, history_length=history_length)
    model.learn(80)
    obs = model.get_env().reset()
    model.policy.save(tmp_path / "policy.pkl")
    policy = EPRPolicy.load(tmp_path / "policy.pkl")
    expected, _ = model.predict(obs, deterministic=True)
    actions, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_allclose(actions, expected, rtol=1e-6)
    # the stand-alone forward takes observations (a fresh window, as predict without a state)
    with th.no_grad():
        scaled = model.policy(th.as_tensor(obs), deterministic=True).numpy()
    np.testing.assert_allclose(model.policy.unscale_action(scaled), expected, rtol=1e-5)
    # model.actor acts on window features: the same action for L = 1, a clear refusal otherwise
    if history_length == 1:
        model.actor.save(tmp_path / "actor.pkl")
        actor = type(model.actor).load(tmp_path / "actor.pkl")
        np.testing.assert_allclose(actor.predict(obs, deterministic=True)[0], expected, rtol=1e-5)
    else:
        with pytest.raises(ValueError, match=r"window.*model\.predict\(obs, state=state"):
            model.actor.predict(obs, deterministic=True)


def test_export_of_the_history_policy_with_torch_jit(small_kwargs):
    """The export path of the docs: trace ``policy.act_on_window`` (torch.onnx.export takes the same module)."""
    model = _pendulum(small_kwargs, history_length=3)
    model.learn(80)

    class Exported(th.nn.Module):
        def __init__(self, policy):
            super().__init__()
            self.policy = policy

        def forward(self, observations, history_actions, history_mask):
            return self.policy.act_on_window(observations, history_actions, history_mask, deterministic=True)

    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    _, state = model.predict(obs, deterministic=True)
    obs, *_ = env.step(env.action_space.sample())
    expected, state = model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)
    example = tuple(th.as_tensor(np.asarray(x), dtype=th.float32) for x in state[:3])
    traced = th.jit.trace(Exported(model.policy).eval(), example)
    with th.no_grad():
        scaled = traced(*example).numpy()
    np.testing.assert_allclose(model.policy.unscale_action(scaled)[0], expected, rtol=1e-5)


def test_replay_buffer_has_sb3_layout(small_kwargs):
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2)
    model = EPR("MlpPolicy", env, seed=0, history_length=2, **small_kwargs)
    model.learn(40)
    buffer = model.replay_buffer
    assert isinstance(buffer.observations, np.ndarray) and isinstance(buffer.next_observations, np.ndarray)
    assert buffer.observations[:20].shape == (20, 2, 3)
    np.testing.assert_array_equal(buffer.observations[1], buffer.next_observations[0])


def test_sac_ranges_are_accepted(small_kwargs):
    for kwargs in (dict(buffer_size=1), dict(tau=0.0)):
        SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, batch_size=4, **kwargs).learn(20)
        model = _pendulum(small_kwargs, learning_starts=10, batch_size=4, **kwargs)
        heads = [p.clone() for p in model.critic_target.parameters()]
        model.learn(20)
        assert model.num_updates > 0
        if kwargs.get("tau") == 0.0:
            assert all(th.equal(a, b) for a, b in zip(heads, model.critic_target.parameters(), strict=True))


def test_save_load_with_and_without_the_replay_buffer(small_kwargs, tmp_path):
    model = _pendulum(small_kwargs)
    model.learn(80)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = EPR.load(tmp_path / "model", env=gym.make("Pendulum-v1"))
    assert _states_equal(loaded.policy.state_dict(), model.policy.state_dict())
    assert loaded.replay_buffer.size() == 0
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.size() == model.replay_buffer.size()
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 140


def test_set_env_and_parameters(small_kwargs, tmp_path):
    model = _pendulum(small_kwargs)
    model.learn(60)
    other = _pendulum(small_kwargs, seed=1)
    assert not _states_equal(other.policy.state_dict(), model.policy.state_dict())
    other.set_parameters(model.get_parameters())
    assert _states_equal(other.policy.state_dict(), model.policy.state_dict())
    parameters = model.get_parameters()
    assert {"policy", "actor.optimizer", "policy.critic_optimizer", "policy.model_optimizer"} <= set(parameters)
    with pytest.raises(RuntimeError, match="not_a_key"):
        other.set_parameters({"policy": {"not_a_key": th.zeros(1)}}, exact_match=True)
    new_env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    model.set_env(new_env)
    model.learn(40, reset_num_timesteps=False)
    assert model.get_env() is new_env and model.num_timesteps == 100
    with pytest.raises(ValueError):
        model.set_env(gym.make("MountainCarContinuous-v0"))


def test_save_exclude_and_include(small_kwargs, tmp_path):
    model = _pendulum(small_kwargs, verbose=0)
    model.save(tmp_path / "excluded", exclude=["verbose"])
    assert EPR.load(tmp_path / "excluded").verbose == 0  # the class default
    model.verbose = 2
    model.save(tmp_path / "excluded2", exclude=["verbose"])
    assert EPR.load(tmp_path / "excluded2").verbose == 0
    model.learn(10)  # the rollout window exists now; it is not saved by default
    model.save(tmp_path / "default")
    assert EPR.load(tmp_path / "default").rollout_window is None
    model.save(tmp_path / "included", include=["_rollout_window"])
    window = EPR.load(tmp_path / "included").rollout_window
    assert window is not None
    np.testing.assert_array_equal(window.observations, model.rollout_window.observations)


def test_cnn_policy(small_kwargs, tmp_path):
    env = FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, discrete=False)
    kwargs = {**small_kwargs, "buffer_size": 300, "learning_starts": 30, "batch_size": 8}
    kwargs["policy_kwargs"] = {**kwargs["policy_kwargs"], "features_extractor_kwargs": dict(features_dim=16)}
    model = EPR("CnnPolicy", env, history_length=2, seed=0, **kwargs)
    model.learn(40)
    obs = model.get_env().reset()
    model.save(tmp_path / "cnn")
    loaded = EPR.load(tmp_path / "cnn")
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    with th.no_grad():
        assert model.policy(th.as_tensor(obs), deterministic=True).shape == (1, 5)


def test_vec_normalize_with_checkpoints(small_kwargs, tmp_path):
    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), gamma=0.99)
    model = EPR("MlpPolicy", env, seed=0, **small_kwargs)
    checkpoint = CheckpointCallback(
        save_freq=50, save_path=str(tmp_path), name_prefix="epr", save_replay_buffer=True, save_vecnormalize=True
    )
    model.learn(100, callback=checkpoint)
    saved = sorted(p.name for p in tmp_path.iterdir())
    assert {"epr_100_steps.zip", "epr_replay_buffer_100_steps.pkl", "epr_vecnormalize_100_steps.pkl"} <= set(saved)
    restored_env = VecNormalize.load(
        str(tmp_path / "epr_vecnormalize_100_steps.pkl"), DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    )
    np.testing.assert_allclose(restored_env.obs_rms.mean, env.obs_rms.mean)
    loaded = EPR.load(tmp_path / "epr_100_steps.zip", env=restored_env)
    loaded.load_replay_buffer(tmp_path / "epr_replay_buffer_100_steps.pkl")
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 140


def test_callback_that_cancels_training(small_kwargs):
    model = _pendulum(small_kwargs)
    model.learn(10_000, callback=StopTrainingOnMaxEpisodes(max_episodes=1))
    assert model.num_timesteps == 200  # one Pendulum episode


def test_same_seed_same_run_with_the_state(small_kwargs):
    def run():
        model = _pendulum(small_kwargs, history_length=2)
        model.learn(80)
        env = gym.make("Pendulum-v1")
        obs, _ = env.reset(seed=3)
        state, actions = None, []
        for step in range(5):
            action, state = model.predict(obs, state=state, episode_start=np.array([step == 0]))
            actions.append(action)
            obs, *_ = env.step(action)
        return model.policy.state_dict(), np.array(actions)

    (params_a, actions_a), (params_b, actions_b) = run(), run()
    assert _states_equal(params_a, params_b)
    np.testing.assert_array_equal(actions_a, actions_b)


def test_gsde(small_kwargs):
    model = _pendulum(small_kwargs, use_sde=True, sde_sample_freq=4, history_length=2)
    model.learn(80)
    assert model.num_updates > 0
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=1)
    assert np.isfinite(mean)


def test_replay_buffer_class_is_a_history_buffer(small_kwargs):
    assert isinstance(_pendulum(small_kwargs).replay_buffer, HistoryReplayBuffer)
