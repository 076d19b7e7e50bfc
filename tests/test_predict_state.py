"""predict() without the history state: the SB3 habit `action, _ = model.predict(obs)` warns once when L > 1."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

from sb3_epr import EPR


def history_warnings(record):
    return [w for w in record if "without a state" in str(w.message)]


def test_repeated_predict_without_state_warns_once_naming_the_fix(small_kwargs):
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=4, seed=0, **small_kwargs)
    env = gym.make("PendulumNoVel-v1")
    obs, _ = env.reset(seed=0)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        action, _ = model.predict(obs, deterministic=True)  # the first call: a fresh window, silent
        assert history_warnings(record) == []
        for _ in range(5):
            obs, *_ = env.step(action)
            action, _ = model.predict(obs, deterministic=True)
    found = history_warnings(record)
    assert len(found) == 1, [str(w.message) for w in record]
    message = str(found[0].message)
    assert "state=state" in message and "episode_start" in message and "evaluate_policy" in message
    assert found[0].filename == __file__  # points at the caller's line

    # once per model: a second model warns again
    other = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=4, seed=0, **small_kwargs)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        other.predict(obs)
        other.predict(obs)
    assert len(history_warnings(record)) == 1


def test_predict_with_state_and_history_length_one_stay_silent(small_kwargs):
    env = gym.make("PendulumNoVel-v1")
    model = EPR("MlpPolicy", env, history_length=4, seed=0, **small_kwargs)
    mdp = EPR("MlpPolicy", "Pendulum-v1", history_length=1, seed=0, **small_kwargs)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for _ in range(2):  # two evaluations in a row, each starting with state=None as evaluate_policy does
            obs, _ = env.reset(seed=0)
            state, start = None, np.array([True])
            for _ in range(5):
                action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
                obs, *_ = env.step(action)
                start = np.array([False])
        for _ in range(5):
            mdp.predict(obs)
        # an explicit episode start with no state is a deliberate fresh window
        for _ in range(3):
            model.predict(obs, episode_start=np.array([True]))
    assert history_warnings(record) == []


@pytest.mark.parametrize("history_length", [4])
def test_warning_is_not_saved_with_the_model(small_kwargs, tmp_path, history_length):
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=history_length, seed=0, **small_kwargs)
    obs, _ = gym.make("PendulumNoVel-v1").reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.predict(obs)
        model.predict(obs)
    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model", device="cpu")
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        loaded.predict(obs)
        loaded.predict(obs)
    assert len(history_warnings(record)) == 1
