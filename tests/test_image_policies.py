"""EPR on pixels: CnnPolicy and MultiInputPolicy end to end on the FetchReach pixel envs (small images)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.torch_layers import CombinedExtractor, NatureCNN
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from torch import nn

import sb3_epr  # noqa: F401  (registers the pixel envs)
from sb3_epr import EPR
from sb3_epr.common.buffers import DictHistoryReplayBuffer, HistoryReplayBuffer
from sb3_epr.common.torch_layers import SmallCNN, SmallCombinedExtractor

SIZE = 16
# env id, policy, per-step extractor and its kwargs
SETUPS: dict[str, tuple[str, str, type[nn.Module], dict[str, Any]]] = {
    "cnn": ("FetchReachPixelsImage-v4", "CnnPolicy", SmallCNN, dict(features_dim=16, n_channels=8)),
    "multi_input": ("FetchReachPixels-v4", "MultiInputPolicy", SmallCombinedExtractor, dict(cnn_output_dim=16, n_channels=8)),
}


def make_model(
    setup: str, small_kwargs: dict[str, Any], history_length: int, env: gym.Env | None = None, **kwargs: Any
) -> EPR:
    """An EPR with the small sizes of the tests and the setup's policy and small per-step encoder."""
    env_id, policy, extractor, extractor_kwargs = SETUPS[setup]
    policy_kwargs = {
        **small_kwargs["policy_kwargs"],
        "features_extractor_class": extractor,
        "features_extractor_kwargs": extractor_kwargs,
    }
    env = gym.make(env_id, width=SIZE, height=SIZE) if env is None else env
    options = {**small_kwargs, "buffer_size": 2_000, "seed": 0, **kwargs, "policy_kwargs": policy_kwargs}
    return EPR(policy, env, history_length=history_length, **options)


def unbatch(obs: Any) -> Any:
    """The observation of the first env of a VecEnv."""
    return {key: value[0] for key, value in obs.items()} if isinstance(obs, dict) else obs[0]


def conv_weights(module: nn.Module) -> list[th.Tensor]:
    return [param for sub in module.modules() if isinstance(sub, nn.Conv2d) for param in sub.parameters()]


@pytest.mark.parametrize("setup", list(SETUPS))
def test_learn_on_pixels_trains_the_encoder(setup, small_kwargs):
    model = make_model(setup, small_kwargs, history_length=3)
    assert isinstance(model.replay_buffer, DictHistoryReplayBuffer if setup == "multi_input" else HistoryReplayBuffer)
    before = [w.detach().clone() for w in conv_weights(model.policy)]
    assert len(before) == 6  # the three convolutions (weight and bias) of one SmallCNN
    model.learn(200)
    assert model.num_timesteps == 200
    assert model.num_updates == 200 - small_kwargs["learning_starts"]
    # the per-step encoder is trained (by f, g and the critic)
    assert all(not th.equal(b, a) for b, a in zip(before, conv_weights(model.policy), strict=True))
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    # the env's own episodes (50 steps) run through predict with the window as state
    _, lengths = evaluate_policy(model, model.get_env(), n_eval_episodes=1, return_episode_rewards=True)
    assert lengths == [50]
    # the state that predict returns is the window of the last L observations it was given
    env = model.get_env()
    obs, state, start = env.reset(), None, np.ones(1, dtype=bool)
    seen = []
    for _ in range(4):
        seen.append(obs)
        _, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        obs, _, done, _ = env.step(state.last_actions * 0)  # any action
        start = done
    np.testing.assert_array_equal(state.history_mask, np.ones((1, 3)))
    for key in ("observation",) if isinstance(seen[0], dict) and "observation" in seen[0] else ():
        np.testing.assert_array_equal(state.observations[key][:, -1], seen[-1][key])


@pytest.mark.parametrize(
    "env_id, policy, extractor",
    [("FetchReachPixelsImage-v4", "CnnPolicy", NatureCNN), ("FetchReachPixels-v4", "MultiInputPolicy", CombinedExtractor)],
)
def test_default_extractors_at_36x36(env_id, policy, extractor, small_kwargs):
    """The aliases' defaults (NatureCNN, CombinedExtractor) work at NatureCNN's smallest size."""
    model = EPR(policy, gym.make(env_id, width=36, height=36), history_length=2, buffer_size=500, seed=0, **small_kwargs)
    assert type(model.policy.features_extractor) is extractor
    model.learn(small_kwargs["learning_starts"] + 10)
    assert model.num_updates == 10


@pytest.mark.parametrize("setup", list(SETUPS))
def test_clear_error_for_images_too_small_for_nature_cnn(setup, small_kwargs):
    env_id, policy, extractor, _ = SETUPS[setup]
    with pytest.raises(ValueError, match=rf"at least 36x36.*features_extractor_class={extractor.__name__}"):
        EPR(policy, gym.make(env_id, width=SIZE, height=SIZE), **small_kwargs)


@pytest.mark.parametrize("setup", list(SETUPS))
def test_conv_encoder_is_shared_across_window_steps(setup, small_kwargs):
    length = 4
    model = make_model(setup, small_kwargs, history_length=length)
    policy = model.policy
    # one encoder for the L steps: the conv weights of the policy are those of a single per-step extractor
    _, _, extractor, extractor_kwargs = SETUPS[setup]
    reference = extractor(policy.observation_space, **extractor_kwargs)
    assert [w.shape for w in conv_weights(policy)] == [w.shape for w in conv_weights(reference)]
    assert len(conv_weights(policy)) == len(conv_weights(policy.features_extractor)) == 6

    # a window whose first and last frames are the same (real) image, with other images in between
    first = unbatch(model.get_env().reset())
    image = first["image"] if isinstance(first, dict) else first

    def with_image(new_image: np.ndarray) -> Any:
        return {**first, "image": new_image} if isinstance(first, dict) else new_image

    frames = [first, with_image(255 - image), with_image(np.roll(image, SIZE // 2, axis=2)), first]

    def stack(items: list[Any]) -> Any:
        if isinstance(items[0], dict):
            return {key: th.as_tensor(np.stack([item[key] for item in items]))[None] for key in items[0]}
        return th.as_tensor(np.stack(items))[None]

    window = stack(frames)  # (1, L, ...)
    actions = th.zeros(1, length - 1, model.action_space.shape[0])
    mask = th.ones(1, length)
    with th.no_grad():
        history = policy.history_features(window, actions, mask)
        step_dim = policy.features_extractor.features_dim
        per_step = history[0, : length * step_dim].view(length, step_dim)
        one = stack([frames[0]])  # (1, 1, ...) -> a batch of one single observation
        alone = policy.step_features({k: v[:, 0] for k, v in one.items()} if isinstance(one, dict) else one[:, 0])[0]
    assert th.equal(per_step[0], per_step[-1])
    assert not th.equal(per_step[0], per_step[1])  # a different frame gives different features
    th.testing.assert_close(per_step[0], alone)
    # a padded (masked) step contributes zeros
    with th.no_grad():
        padded = policy.history_features(window, actions, th.tensor([[0.0, 1.0, 1.0, 1.0]]))
    assert th.count_nonzero(padded[0, :step_dim]) == 0
    th.testing.assert_close(padded[0, step_dim : length * step_dim], history[0, step_dim : length * step_dim])


@pytest.mark.parametrize("setup", list(SETUPS))
def test_save_load_same_deterministic_actions(setup, small_kwargs, tmp_path):
    model = make_model(setup, small_kwargs, history_length=3)
    model.learn(small_kwargs["learning_starts"] + 30)
    model.save(tmp_path / "epr_pixels")
    loaded = EPR.load(tmp_path / "epr_pixels", device="cpu")
    assert type(loaded.policy.features_extractor) is SETUPS[setup][2]
    saved = model.policy.state_dict()
    for name, value in loaded.policy.state_dict().items():
        assert th.equal(value, saved[name]), name

    vec_env = model.get_env()
    vec_env.seed(3)
    obs = vec_env.reset()
    state_a = state_b = None
    start = np.array([True])
    actions = []
    for _ in range(12):
        action_a, state_a = model.predict(obs, state=state_a, episode_start=start, deterministic=True)
        action_b, state_b = loaded.predict(obs, state=state_b, episode_start=start, deterministic=True)
        np.testing.assert_array_equal(action_a, action_b)
        actions.append(action_a)
        obs, *_ = vec_env.step(action_a)
        start = np.array([False])
    assert np.ptp(np.array(actions), axis=0).max() > 0  # the actions follow the frames (not a constant)


class RecordObservations(gym.Wrapper):
    """Keep every observation the env returns, flagged True when it is the last one of an episode."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.record: list[tuple[Any, bool]] = []

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self.record.append((obs, False))
        return obs, info

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.record.append((obs, terminated or truncated))
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize("setup", list(SETUPS))
def test_buffer_stores_each_frame_once_as_uint8(setup, small_kwargs):
    env_id = SETUPS[setup][0]
    n_steps, capacity = 110, 500  # two 50-step episodes and a part of the third; storage only, no updates

    env = RecordObservations(gym.make(env_id, width=SIZE, height=SIZE))
    options = dict(buffer_size=capacity, optimize_memory_usage=True, learning_starts=n_steps)
    model = make_model(setup, small_kwargs, history_length=4, env=env, **options)
    buffer = model.replay_buffer
    frames = buffer.observations["image"] if setup == "multi_input" else buffer.observations
    assert frames.dtype == np.uint8
    assert frames.shape == (capacity, 1, 3, SIZE, SIZE)
    assert buffer.next_observations in ({}, None)  # o_{t+1} is read from the next slot, not stored twice
    assert frames.nbytes == capacity * 3 * SIZE * SIZE
    buffer_class = type(buffer)
    single = buffer_class(
        capacity, buffer.observation_space, buffer.action_space, optimize_memory_usage=True, history_length=1
    )
    def stored_bytes(observations):
        return sum(a.nbytes for a in observations.values()) if isinstance(observations, dict) else observations.nbytes

    assert stored_bytes(buffer.observations) == stored_bytes(single.observations)

    model.learn(n_steps)
    record = model.env.envs[0].env.record  # type: ignore[union-attr]
    seen = [obs for obs, last in record if not last]  # what the agent saw, in order (final frames are kept aside)
    expected = np.stack([obs["image"] if isinstance(obs, dict) else obs for obs in seen[:n_steps]])
    np.testing.assert_array_equal(frames[:n_steps, 0], expected)
    assert len(buffer._final_observations) == 2  # the two finished episodes

    samples = buffer.sample(8)
    images = samples.observations["image"] if isinstance(samples.observations, dict) else samples.observations
    assert images.dtype == th.uint8
    assert images.shape == (8, 4, 3, SIZE, SIZE)


def test_dict_windows_with_vec_normalize(small_kwargs):
    """The Dict windows are normalized by VecNormalize key by key (the goal), the image stays raw uint8."""
    env = VecNormalize(DummyVecEnv([lambda: gym.make("FetchReachPixels-v4", width=SIZE, height=SIZE)]), norm_obs_keys=["goal"])
    model = make_model("multi_input", small_kwargs, history_length=2, env=env)
    model.learn(small_kwargs["learning_starts"] + 5)  # windows are sampled through VecNormalize (its keys intact)
    assert model.num_updates == 5
    buffer = model.replay_buffer
    batch_inds = np.array([10, 20, 30])  # inside the first 50-step episode: both steps of each window are valid
    samples = buffer.samples_at(batch_inds, env_indices=np.zeros(3, dtype=int), env=env)
    raw_goals = buffer.observations["goal"][np.stack([batch_inds - 1, batch_inds], axis=1), 0]  # (3, 2, 3)
    rms = env.obs_rms["goal"]
    expected = np.clip((raw_goals - rms.mean) / np.sqrt(rms.var + env.epsilon), -env.clip_obs, env.clip_obs)
    np.testing.assert_allclose(samples.observations["goal"].numpy(), expected, rtol=1e-5, atol=1e-6)
    assert samples.observations["image"].dtype == th.uint8
    raw_images = buffer.observations["image"][np.stack([batch_inds - 1, batch_inds], axis=1), 0]
    np.testing.assert_array_equal(samples.observations["image"].numpy(), raw_images)
