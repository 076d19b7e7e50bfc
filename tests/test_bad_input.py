"""Bad input raises a clear exception, naming the problem, before training starts."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC

from sb3_epr import EPR


def test_discrete_action_space_is_refused():
    with pytest.raises(TypeError, match=r"continuous control.*Box action space"):
        EPR("MlpPolicy", "CartPole-v1")


@pytest.mark.parametrize("history_length", [0, -2])
def test_history_length_below_one(history_length):
    with pytest.raises(ValueError, match="history_length must be a positive integer"):
        EPR("MlpPolicy", "Pendulum-v1", history_length=history_length)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(embedding_dim=0), "embedding_dim"),
        (dict(n_random_features=-1), "n_random_features"),
        (dict(batch_size=0), "batch_size"),
        (dict(buffer_size=0), "buffer_size"),
        (dict(representation_updates=0), "representation_updates"),
        (dict(n_extra_negatives=-1), "n_extra_negatives"),
        (dict(model_tau=0.0), "model_tau"),
        (dict(random_action_prob=1.5), "random_action_prob"),
        (dict(policy_kwargs=dict(net_arch=dict(f=[0]))), "net_arch\\['f'\\]"),
        (dict(policy_kwargs=dict(net_arch=dict(qf=[64, 64]))), "net_arch\\['qf'\\]"),
        (dict(policy_kwargs=dict(net_arch=dict(vf=[64]))), "Unknown net_arch keys"),
    ],
)
def test_bad_sizes(kwargs, name):
    with pytest.raises((ValueError, TypeError), match=name):
        EPR("MlpPolicy", "Pendulum-v1", **kwargs)


@pytest.mark.parametrize("name, value", [("n_random_features", 512), ("history_length", 4), ("embedding_dim", 32)])
def test_policy_kwargs_that_name_an_argument_of_epr_are_refused(name, value):
    # EPR passes these to the policy itself: in policy_kwargs they would be overridden by EPR's own value
    with pytest.raises(ValueError, match=rf"policy_kwargs \['{name}'\] are arguments of EPR itself"):
        EPR("MlpPolicy", "Pendulum-v1", policy_kwargs={name: value})
    model = EPR("MlpPolicy", "Pendulum-v1", **{name: value})
    assert getattr(model.policy, name) == value


def test_predict_wrong_observation_shape(small_kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", **small_kwargs)
    with pytest.raises(ValueError, match="Unexpected observation shape"):
        model.predict(np.zeros(4, dtype=np.float32))


def test_predict_state_from_other_history_length(small_kwargs):
    short = EPR("MlpPolicy", "Pendulum-v1", history_length=2, **small_kwargs)
    long = EPR("MlpPolicy", "Pendulum-v1", history_length=4, **small_kwargs)
    obs = np.zeros(3, dtype=np.float32)
    _, state = short.predict(obs)
    with pytest.raises(ValueError, match=r"windows of length 2.*history_length=4"):
        long.predict(obs, state=state, episode_start=np.array([False]))
    with pytest.raises(ValueError, match="HistoryState"):
        long.predict(obs, state=np.zeros(3), episode_start=np.array([False]))


def test_load_of_a_file_that_is_not_epr(tmp_path):
    SAC("MlpPolicy", "Pendulum-v1").save(tmp_path / "sac")
    with pytest.raises(ValueError, match="not an EPR model"):
        EPR.load(tmp_path / "sac")
    (tmp_path / "garbage.zip").write_bytes(b"definitely not a zip archive")
    with pytest.raises(ValueError, match="not a model saved by EPR"):
        EPR.load(tmp_path / "garbage.zip")
    with pytest.raises(FileNotFoundError, match="No EPR model"):
        EPR.load(tmp_path / "missing")


class NaNAfter(gym.Wrapper):
    """Emits a NaN observation (or reward) after a few steps."""

    def __init__(self, env, where, after=30):
        super().__init__(env)
        self.where, self.after, self.t = where, after, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if self.t >= self.after:
            if self.where == "obs":
                obs = obs.copy()
                obs[0] = np.nan
            else:
                reward = float("inf")
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize("where, what", [("obs", "observation"), ("reward", "reward")])
def test_nan_from_the_env_is_refused(small_kwargs, where, what):
    model = EPR("MlpPolicy", NaNAfter(gym.make("Pendulum-v1"), where), **small_kwargs)
    with pytest.raises(ValueError, match=rf"{what}.*NaN or inf"):
        model.learn(100)
    assert model.replay_buffer.size() == 29  # nothing non-finite was stored
    for param in model.policy.parameters():
        assert np.isfinite(param.detach().numpy()).all()
