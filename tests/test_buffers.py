"""HistoryReplayBuffer windows against a brute-force reference built from the raw trajectories."""

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_epr.common.buffers import DictHistoryReplayBuffer, HistoryReplayBuffer

OBS_SPACE = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
ACTION_SPACE = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


def simulate(n_envs: int, n_steps: int, episode_lengths: list[list[int]], truncations: list[list[bool]]):
    """Raw trajectories: per env a list of step records, and the transitions as fed to buffer.add."""
    records = [[] for _ in range(n_envs)]
    episode_idx = [0] * n_envs
    step_in_episode = [0] * n_envs
    feeds = []
    for t in range(n_steps):
        obs, next_obs, actions, rewards, dones, infos = [], [], [], [], [], []
        for e in range(n_envs):
            lengths = episode_lengths[e]
            length = lengths[episode_idx[e] % len(lengths)]
            truncated = truncations[e][episode_idx[e] % len(truncations[e])]
            o = np.array([e, t], dtype=np.float32)
            done = step_in_episode[e] == length - 1
            # the final observation of an episode differs from the next reset observation
            nxt = np.array([e, t + 0.5], dtype=np.float32) if done else np.array([e, t + 1], dtype=np.float32)
            action = np.array([e / 10, t / 1000], dtype=np.float32)
            records[e].append(
                dict(obs=o, next_obs=nxt, action=action, reward=float(t), done=done, truncated=done and truncated,
                     step=step_in_episode[e])
            )
            obs.append(o)
            next_obs.append(nxt)
            actions.append(action)
            rewards.append(float(t))
            dones.append(done)
            infos.append({"TimeLimit.truncated": done and truncated})
            if done:
                episode_idx[e] += 1
                step_in_episode[e] = 0
            else:
                step_in_episode[e] += 1
        feeds.append((np.array(obs), np.array(next_obs), np.array(actions), np.array(rewards), np.array(dones), infos))
    return records, feeds


def expected_window(records, e, s, length, oldest):
    """Brute force: the window of step s of env e, with the steps before ``oldest`` no longer stored."""
    rec = records[e]
    j = rec[s]["step"]
    obs = np.zeros((length, 2), dtype=np.float32)
    acts = np.zeros((length, 2), dtype=np.float32)
    mask = np.zeros(length, dtype=bool)
    for k in range(length):
        src = s - k
        if k <= j and src >= oldest:
            obs[length - 1 - k] = rec[src]["obs"]
            acts[length - 1 - k] = rec[src]["action"]
            mask[length - 1 - k] = True
    next_obs = np.concatenate([obs[1:], rec[s]["next_obs"][None]], axis=0)
    next_mask = np.concatenate([mask[1:], [True]])
    return obs, acts, mask, next_obs, next_mask


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n_envs=st.sampled_from([1, 3]),
    length=st.sampled_from([1, 2, 5]),
    capacity=st.integers(3, 12),
    n_steps=st.integers(1, 30),
    optimize=st.booleans(),
    handle_timeout=st.booleans(),
    data=st.data(),
)
def test_windows_match_brute_force(n_envs, length, capacity, n_steps, optimize, handle_timeout, data):
    episode_lengths = [data.draw(st.lists(st.integers(1, 7), min_size=1, max_size=5)) for _ in range(n_envs)]
    truncations = [data.draw(st.lists(st.booleans(), min_size=1, max_size=5)) for _ in range(n_envs)]
    records, feeds = simulate(n_envs, n_steps, episode_lengths, truncations)
    buffer = HistoryReplayBuffer(
        capacity * n_envs,
        OBS_SPACE,
        ACTION_SPACE,
        device="cpu",
        n_envs=n_envs,
        optimize_memory_usage=optimize,
        handle_timeout_termination=handle_timeout,
        history_length=length,
    )
    for feed in feeds:
        buffer.add(*feed)

    # oldest step still fully stored (the write head overwrote what came before)
    oldest = max(0, n_steps - capacity + (1 if optimize else 0))
    steps = np.arange(oldest, n_steps)
    for e in range(n_envs):
        positions = steps % capacity
        samples = buffer.samples_at(positions, env_indices=np.full(len(steps), e))
        for row, s in enumerate(steps):
            obs, acts, mask, next_obs, next_mask = expected_window(records, e, int(s), length, oldest)
            np.testing.assert_array_equal(samples.observations[row].numpy(), obs)
            np.testing.assert_array_equal(samples.history_mask[row].numpy(), mask.astype(np.float32))
            np.testing.assert_array_equal(samples.history_actions[row].numpy(), acts[:-1])
            np.testing.assert_array_equal(samples.actions[row].numpy(), acts[-1])
            np.testing.assert_array_equal(samples.next_observations[row].numpy(), next_obs)
            np.testing.assert_array_equal(samples.next_history_mask[row].numpy(), next_mask.astype(np.float32))
            np.testing.assert_array_equal(samples.next_history_actions[row].numpy(), acts[1:])
            rec = records[e][s]
            terminated = rec["done"] and not (handle_timeout and rec["truncated"])
            assert samples.dones[row, 0].item() == float(terminated)
            assert samples.rewards[row, 0].item() == rec["reward"]


@pytest.mark.parametrize("optimize", [False, True])
def test_random_sampling_only_returns_stored_steps(optimize):
    _, feeds = simulate(2, 25, [[4, 3], [6]], [[True], [False]])
    buffer = HistoryReplayBuffer(20, OBS_SPACE, ACTION_SPACE, "cpu", n_envs=2, optimize_memory_usage=optimize,
                                 history_length=3)
    for feed in feeds:
        buffer.add(*feed)
    samples = buffer.sample(500)
    steps = samples.observations[:, -1, 1].numpy()
    oldest = 25 - 10 + (1 if optimize else 0)
    assert steps.min() >= oldest and steps.max() <= 24
    # masked steps are zero and mask is contiguous from the end (no holes)
    mask = samples.history_mask.numpy()
    assert np.all(np.diff(mask, axis=1) >= 0)
    assert np.all(samples.observations.numpy()[mask == 0] == 0)


def test_memory_does_not_grow_with_history_length():
    sizes = {}
    for length in (1, 8):
        buffer = HistoryReplayBuffer(1000, OBS_SPACE, ACTION_SPACE, "cpu", history_length=length)
        sizes[length] = buffer.observations.nbytes + buffer.next_observations.nbytes + buffer.actions.nbytes
    assert sizes[1] == sizes[8]
    sb3 = ReplayBuffer(1000, OBS_SPACE, ACTION_SPACE, "cpu")
    ours = HistoryReplayBuffer(1000, OBS_SPACE, ACTION_SPACE, "cpu", history_length=8)
    sb3_bytes = sum(a.nbytes for a in (sb3.observations, sb3.next_observations, sb3.actions, sb3.rewards, sb3.dones,
                                       sb3.timeouts))
    ours_bytes = sum(a.nbytes for a in (ours.observations, ours.next_observations, ours.actions,
                                        ours.rewards, ours.dones, ours.timeouts, ours.episode_steps))
    assert ours_bytes <= 1.1 * sb3_bytes


def test_dict_buffer_stores_images_once_as_uint8():
    space = spaces.Dict({"image": spaces.Box(0, 255, (3, 8, 8), np.uint8), "goal": spaces.Box(-1, 1, (3,), np.float32)})
    buffer = DictHistoryReplayBuffer(50, space, ACTION_SPACE, "cpu", history_length=4, optimize_memory_usage=True)
    assert buffer.observations["image"].dtype == np.uint8
    assert buffer.observations["image"].shape == (50, 1, 3, 8, 8)
    assert buffer.next_observations == {}
    for t in range(10):
        obs = {"image": np.full((1, 3, 8, 8), t, np.uint8), "goal": np.full((1, 3), t, np.float32)}
        nxt = {"image": np.full((1, 3, 8, 8), t + 1, np.uint8), "goal": np.full((1, 3), t + 1, np.float32)}
        buffer.add(obs, nxt, np.zeros((1, 2)), np.zeros(1), np.array([False]), [{}])
    samples = buffer.samples_at(np.array([5]), env_indices=np.array([0]))
    assert samples.observations["image"].shape == (1, 4, 3, 8, 8)
    assert samples.observations["image"][0, :, 0, 0, 0].tolist() == [2, 3, 4, 5]
    assert samples.next_observations["goal"][0, :, 0].tolist() == [3, 4, 5, 6]


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_data_is_refused(bad):
    buffer = HistoryReplayBuffer(10, OBS_SPACE, ACTION_SPACE, "cpu")
    obs = np.zeros((1, 2), np.float32)
    with pytest.raises(ValueError, match=r"reward.*NaN or inf"):
        buffer.add(obs, obs, np.zeros((1, 2)), np.array([bad]), np.array([False]), [{}])
    with pytest.raises(ValueError, match=r"next observation.*NaN or inf"):
        buffer.add(obs, np.full((1, 2), bad, np.float32), np.zeros((1, 2)), np.zeros(1), np.array([False]), [{}])
    assert buffer.size() == 0


def test_bad_buffer_arguments():
    with pytest.raises(ValueError, match="history_length"):
        HistoryReplayBuffer(10, OBS_SPACE, ACTION_SPACE, history_length=0)
    with pytest.raises(TypeError, match="Box action space"):
        HistoryReplayBuffer(10, OBS_SPACE, spaces.Discrete(3))
