"""Save/load round trips of EPR models and their replay buffers."""

import gymnasium as gym
import numpy as np
import torch as th

from sb3_epr import EPR


def test_round_trip_same_actions_parameters_and_omega(small_kwargs, tmp_path):
    model = EPR("MlpPolicy", "Pendulum-v1", history_length=3, seed=0, **small_kwargs)
    model.learn(150)
    path = tmp_path / "epr_pendulum"
    model.save(path)
    loaded = EPR.load(path, env=gym.make("Pendulum-v1"), device="cpu")

    assert loaded.history_length == 3 and loaded.policy.history_length == 3
    original_params = model.policy.state_dict()
    for name, value in loaded.policy.state_dict().items():
        assert th.equal(value, original_params[name]), name
    assert th.equal(loaded.policy.random_directions, model.policy.random_directions)
    assert loaded.policy.random_directions.shape == (16, 8)

    # same deterministic actions, also mid-episode with the state passed back in
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=1)
    state_a = state_b = None
    start = np.array([True])
    for _ in range(15):
        action_a, state_a = model.predict(obs, state=state_a, episode_start=start, deterministic=True)
        action_b, state_b = loaded.predict(obs, state=state_b, episode_start=start, deterministic=True)
        np.testing.assert_array_equal(action_a, action_b)
        obs, *_ = env.step(action_a)
        start = np.array([False])
    # a state produced by one model continues in the other
    action_c, _ = loaded.predict(obs, state=state_a, episode_start=start, deterministic=True)
    action_d, _ = model.predict(obs, state=state_a, episode_start=start, deterministic=True)
    np.testing.assert_array_equal(action_c, action_d)

    # learning continues after load(env=...)
    loaded.learn(100)
    assert loaded.num_timesteps == 100
    assert loaded.num_updates > 0


def test_replay_buffer_round_trip_and_resume(small_kwargs, tmp_path):
    model = EPR("MlpPolicy", "Pendulum-v1", history_length=2, seed=0, optimize_memory_usage=True, **small_kwargs)
    model.learn(300)  # one full episode: its final observation is kept aside
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = EPR.load(tmp_path / "model", env=gym.make("Pendulum-v1"))
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.size() == 300
    np.testing.assert_array_equal(loaded.replay_buffer.observations, model.replay_buffer.observations)
    assert loaded.replay_buffer._final_observations.keys() == model.replay_buffer._final_observations.keys()
    np.random.seed(0)
    a = model.replay_buffer.sample(64)
    np.random.seed(0)
    b = loaded.replay_buffer.sample(64)
    assert th.equal(a.next_observations, b.next_observations)
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.replay_buffer.size() == 400
    assert loaded.num_timesteps == 400
