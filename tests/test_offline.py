"""Offline EPR with an LCB: datasets (Minari built locally, SB3 buffers, dicts, npz), windows, pessimism, bad input."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_epr import EPR
from sb3_epr.common.bonus import ConfidenceBonusCallback

minari = pytest.importorskip("minari")


def scripted_action(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A PD-like controller on Pendulum with little noise: the dataset covers a thin band of actions."""
    cos, sin, velocity = obs
    return np.clip(np.array([-2.0 * np.arctan2(sin, cos) - 0.5 * velocity]) + 0.05 * rng.normal(), -2.0, 2.0).astype(
        np.float32
    )


@pytest.fixture(scope="module")
def minari_dataset(tmp_path_factory):
    import os

    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path_factory.mktemp("minari"))
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=100))
    rng = np.random.default_rng(0)
    for episode in range(8):
        obs, _ = env.reset(seed=episode)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(scripted_action(obs, rng))
            done = terminated or truncated
    dataset = env.create_dataset(dataset_id="pendulum/scripted-v0", algorithm_name="scripted PD", author="tests")
    env.close()
    return dataset


def offline_model(seed: int = 0, **kwargs) -> EPR:
    kwargs = {
        "batch_size": 64,
        "embedding_dim": 8,
        "n_random_features": 32,
        "policy_kwargs": dict(net_arch=dict(pi=[32], f=[32], g=[32], qf=[32])),
        **kwargs,
    }
    return EPR("MlpPolicy", gym.make("Pendulum-v1", max_episode_steps=100), seed=seed, **kwargs)


def test_minari_dataset_trains_offline_and_evaluates(minari_dataset):
    model = offline_model(bonus_coef=1.0, history_length=2)
    env_steps = []
    model.env.env_method("reset")  # type: ignore[union-attr]
    original_step = model.env.step  # type: ignore[union-attr]
    model.env.step = lambda actions: env_steps.append(1) or original_step(actions)  # type: ignore[union-attr]
    model.learn_offline("pendulum/scripted-v0", gradient_steps=150, log_interval=0, ood_penalty=True)  # by local id
    assert env_steps == []  # the env is never stepped
    assert model.replay_buffer.size() == minari_dataset.total_steps == 800
    assert model.num_timesteps == 150 and model.num_updates == 150
    assert model.logger.name_to_value["train/bonus_mean"] > 0
    assert np.isfinite(model.logger.name_to_value["train/ood_penalty_loss"])
    rewards, lengths = evaluate_policy(
        model, gym.make("Pendulum-v1", max_episode_steps=100), n_eval_episodes=1, return_episode_rewards=True
    )
    assert lengths == [100] and np.isfinite(rewards).all()  # the window runs a whole episode through predict
    # the object works as the id does
    other = offline_model(history_length=2)
    other.learn_offline(minari_dataset, gradient_steps=5)
    assert other.replay_buffer.size() == 800


def _lcb_q_gap(model: EPR, data, beta: float) -> float:
    """
    mean Q^(x, a_data) - mean Q^(x, a_ood), with a_ood the action of opposite sign at full scale and Q^ the Q the
    model plans with: min_j Q_j - beta b under the LCB (Sigma refreshed with the final f), min_j Q_j without it.
    """
    policy = model.policy
    with th.no_grad():
        history = policy.history_features(data.observations, data.history_actions, data.history_mask)
        ood = -th.sign(data.actions) * th.ones_like(data.actions)
        q = {}
        for name, actions in (("data", data.actions), ("ood", ood)):
            q[name] = policy.q_values(history, actions).min(dim=1).values
            if beta:
                q[name] = q[name] - beta * model.elliptical_bonus(policy.phi(history, actions, target=True))
    return float((q["data"] - q["ood"]).mean())


def test_lcb_lowers_q_on_out_of_distribution_actions(minari_dataset):
    gaps, distance = {}, {}
    for beta in (0.0, 5.0):
        # the paper's twin heads on one f in both arms (Sigma needs one phi), so that only the LCB differs
        shared_f = dict(net_arch=dict(pi=[32], f=[32], g=[32], qf=[32]), encoder_per_head=False, n_critics=2)
        model = offline_model(seed=1, bonus_ridge=0.01, bonus_refresh_interval=50, tau=0.02, policy_kwargs=shared_f)
        bonus = ConfidenceBonusCallback(bonus_coef=beta) if beta else None
        model.learn_offline(minari_dataset, gradient_steps=400, callback=bonus, log_interval=0)
        if beta:  # Sigma with the final f
            assert model.elliptical_bonus is not None and model.bonus_state.beta == beta
            model.elliptical_bonus.rebuild(*model.bonus_features_of_buffer(10**6))
        np.random.seed(0)
        data = model.replay_buffer.sample(512)
        gaps[beta] = _lcb_q_gap(model, data, beta)
        with th.no_grad():
            history = model.policy.history_features(data.observations, data.history_actions, data.history_mask)
            distance[beta] = float((model.actor(history, deterministic=True) - data.actions).abs().mean())
    assert distance[5.0] < distance[0.0]  # the actor, maximising Q^, stays nearer the dataset's actions
    assert gaps[0.0] < 0  # without pessimism the critic ranks the unseen actions above the data's
    assert gaps[5.0] > 0  # with the LCB, Q^ on OOD actions is below Q^ on the dataset's actions
    assert gaps[5.0] > gaps[0.0] + 0.5  # and by a clear margin


def _online_model(small_kwargs, history_length=3):
    model = EPR("MlpPolicy", gym.make("Pendulum-v1", max_episode_steps=40), history_length=history_length, seed=0,
                **small_kwargs)
    model.learn(130)
    return model


def _all_windows(buffer):
    inds = np.arange(buffer.size())
    return buffer.samples_at(inds, env_indices=np.zeros(len(inds), dtype=int))


def _assert_same_windows(a, b):
    for name, x, y in zip(a._fields, a, b, strict=True):
        th.testing.assert_close(x, y, msg=name)


def test_windows_identical_to_online_from_saved_buffer_dict_and_npz(small_kwargs, tmp_path):
    online = _online_model(small_kwargs)
    buffer = online.replay_buffer
    expected = _all_windows(buffer)
    assert (expected.history_mask == 0).any() and (expected.history_mask == 1).all(dim=1).any()  # starts in the data

    online.save_replay_buffer(tmp_path / "buffer")
    fresh = _online_model(small_kwargs)
    _assert_same_windows(_all_windows(fresh.load_offline_dataset(str(tmp_path / "buffer.pkl"))), expected)

    n = buffer.size()
    dones, timeouts = buffer.dones[:n, 0], buffer.timeouts[:n, 0]
    arrays = dict(
        observations=buffer.observations[:n, 0],
        next_observations=buffer.next_observations[:n, 0],
        actions=online.policy.unscale_action(buffer.actions[:n, 0]),
        rewards=buffer.rewards[:n, 0],
        terminations=dones & ~timeouts,
        truncations=dones & timeouts,
    )
    _assert_same_windows(_all_windows(fresh.load_offline_dataset(arrays)), expected)
    np.savez(tmp_path / "data.npz", **arrays)
    _assert_same_windows(_all_windows(fresh.load_offline_dataset(str(tmp_path / "data.npz"))), expected)

    # Minari's layout (each episode followed by its final observation) gives the same windows
    ends = np.flatnonzero(dones).tolist() + ([] if dones[n - 1] else [n - 1])
    rows, start = [], 0
    for end in ends:
        rows += [arrays["observations"][start : end + 1], arrays["next_observations"][end : end + 1]]
        start = end + 1
    layout = {**{k: v for k, v in arrays.items() if k != "next_observations"}, "observations": np.concatenate(rows)}
    _assert_same_windows(_all_windows(fresh.load_offline_dataset(layout)), expected)


def _arrays(n=50, obs_dim=3):
    rng = np.random.default_rng(0)
    return dict(
        observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
        next_observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-2, 2, size=(n, 1)).astype(np.float32),
        rewards=rng.normal(size=n),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.arange(n) % 25 == 24,
    )


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: d.pop("rewards"), r"missing the key\(s\) \['rewards'\]"),
        (lambda d: d.pop("truncations"), "missing the key"),
        (lambda d: d["rewards"].__setitem__(7, np.nan), r"rewards contains NaN.*transition 7"),
        (lambda d: d["observations"].__setitem__((3, 1), np.nan), r"observations contains NaN.*transition 3"),
        (lambda d: d.update({k: v[:0] for k, v in d.items()}), "empty"),
        (lambda d: d.update(observations=d["observations"][:, :2], next_observations=d["next_observations"][:, :2]),
         "do not match the model's observation space"),
        (lambda d: d["actions"].__setitem__(0, 5.0), "leave the model's action space"),
        (lambda d: d.pop("next_observations"), "Without next_observations"),
    ],
)
def test_bad_datasets_raise_before_training(change, match):
    model = offline_model()
    data = _arrays()
    change(data)
    params = {k: v.clone() for k, v in model.policy.state_dict().items()}
    with pytest.raises(ValueError, match=match):
        model.learn_offline(data, gradient_steps=10)
    assert model.num_updates == 0
    for name, value in model.policy.state_dict().items():
        assert th.equal(value, params[name]), name


def test_mismatched_minari_spaces_and_unknown_ids_raise(minari_dataset, tmp_path):
    model = EPR("MlpPolicy", "MountainCarContinuous-v0", n_random_features=16, embedding_dim=8)
    with pytest.raises(ValueError, match=r"observation space .* does not match the model's"):
        model.learn_offline(minari_dataset, gradient_steps=5)
    with pytest.raises(ValueError, match="neither a file nor a local Minari dataset"):
        model.learn_offline("nobody/nothing-v0", gradient_steps=5)
    with pytest.raises(TypeError, match="Unsupported offline dataset"):
        model.learn_offline(42, gradient_steps=5)
    with pytest.raises(ValueError, match="gradient_steps"):
        model.learn_offline(_arrays(obs_dim=2), gradient_steps=0)


def _d4rl_arrays():
    """Two episodes in D4RL's layout: rows 0-4 cut by a time-out at row 4, rows 5-8 ending in a termination."""
    rng = np.random.default_rng(1)
    n = 9
    return dict(
        observations=rng.normal(size=(n, 3)).astype(np.float32),
        actions=rng.uniform(-2, 2, size=(n, 1)).astype(np.float32),
        rewards=np.arange(n, dtype=np.float64),
        terminals=np.arange(n) == 8,
        timeouts=np.arange(n) == 4,
    )


def test_d4rl_layout_pairs_next_rows_and_drops_cut_transitions(capsys):
    data = _d4rl_arrays()
    model = offline_model(history_length=2, verbose=1)
    buffer = model.load_offline_dataset(data)
    assert "dropped 1 transitions" in capsys.readouterr().out
    kept = np.array([0, 1, 2, 3, 5, 6, 7, 8])  # row 4 (time-out) has no successor in its episode
    assert buffer.size() == len(kept)
    np.testing.assert_array_equal(buffer.rewards[: len(kept), 0], data["rewards"][kept])
    np.testing.assert_array_equal(buffer.observations[: len(kept), 0], data["observations"][kept])
    next_rows = np.array([1, 2, 3, 4, 6, 7, 8, 8])  # the next row; the final terminal pairs with itself
    np.testing.assert_array_equal(buffer.next_observations[: len(kept), 0], data["observations"][next_rows])
    np.testing.assert_array_equal(buffer.episode_steps[: len(kept), 0], [0, 1, 2, 3, 0, 1, 2, 3])
    samples = _all_windows(buffer)
    np.testing.assert_array_equal(samples.dones[:, 0].numpy(), [0, 0, 0, 0, 0, 0, 0, 1])
    # the window of row 5 starts a new episode: row 3 is not in it
    np.testing.assert_array_equal(samples.history_mask[4].numpy(), [0, 1])


def test_vectorised_load_equals_one_add_per_transition():
    data = _arrays(n=60)
    model = offline_model(history_length=3)
    vectorised = model.load_offline_dataset(data)
    reference = offline_model(history_length=3).load_offline_dataset(data)
    reference.reset()
    reference.start_new_episodes()
    scaled = model.policy.scale_action(data["actions"])
    for t in range(60):
        infos = [{"TimeLimit.truncated": bool(data["truncations"][t])}]
        done = np.array([data["terminations"][t] or data["truncations"][t]])
        reference.add(data["observations"][t : t + 1], data["next_observations"][t : t + 1], scaled[t : t + 1],
                      data["rewards"][t : t + 1], done, infos)
    _assert_same_windows(_all_windows(vectorised), _all_windows(reference))


def test_learn_offline_continues_without_reloading_and_never_replaces_silently(small_kwargs):
    data = _arrays()
    model = offline_model()
    model.learn_offline(data, gradient_steps=5, log_interval=0)
    first_buffer = model.replay_buffer
    model.learn_offline(data, gradient_steps=5, log_interval=0, reset_num_timesteps=False)  # the same object
    assert model.replay_buffer is first_buffer and model.num_updates == 10
    model.learn_offline(model.replay_buffer, gradient_steps=5, log_interval=0, reset_num_timesteps=False)
    assert model.replay_buffer is first_buffer and model.num_updates == 15
    # another dataset while the buffer holds one: refused, the buffer is kept
    with pytest.raises(ValueError, match="would replace the replay buffer"):
        model.learn_offline(_arrays(n=40), gradient_steps=5)
    assert model.replay_buffer is first_buffer
    model.learn_offline(_arrays(n=40), gradient_steps=5, replace_buffer=True)
    assert model.replay_buffer.size() == 40
    # a buffer filled by learn() is refused too
    online = _online_model(small_kwargs, history_length=1)
    online_buffer = online.replay_buffer
    with pytest.raises(ValueError, match=r"holds 130 transitions"):
        online.learn_offline(data, gradient_steps=5)
    assert online.replay_buffer is online_buffer and online.num_updates == 130 - small_kwargs["learning_starts"]


def test_learn_offline_takes_a_loaded_buffer_and_checks_its_window():
    data = _arrays()
    buffer = offline_model(history_length=2).load_offline_dataset(data)
    model = offline_model(history_length=2)
    model.learn_offline(buffer, gradient_steps=3, log_interval=0)
    assert model.replay_buffer is buffer and model.num_updates == 3
    with pytest.raises(ValueError, match="windows of 2 steps"):
        offline_model(history_length=3).learn_offline(buffer, gradient_steps=3)
