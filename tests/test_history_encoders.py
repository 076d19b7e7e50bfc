"""History encoders (mlp, gru, transformer): mask invariance, rl-zoo3 HistoryWrapper layout, EPR's f, save/load."""

import os
import pathlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import rl_zoo3.exp_manager
import torch as th
import yaml
from rl_zoo3.wrappers import HistoryWrapper
from stable_baselines3 import SAC

from sb3_epr import EPR
from sb3_epr.epr.policies import EncoderPerHead
from sb3_epr.common.history_encoders import (
    FlattenSequenceEncoder,
    GRUSequenceEncoder,
    HistoryWrapperExtractor,
    TransformerSequenceEncoder,
    WindowEmbedding,
    history_wrapper_layout,
    make_sequence_encoder,
    window_steps,
)

ROOT = pathlib.Path(__file__).resolve().parent.parent
BENCHMARK_CONFIGS = ROOT / "zoo_configs" / "benchmark"
SEQUENCE_ENCODERS = {"gru": dict(hidden_dim=8), "transformer": dict(model_dim=8, n_heads=2, n_layers=2, ff_dim=16)}
# prefix padding of 3, 1, 0 and 4 steps (the last step is always inside the episode)
MASK = th.tensor([[0, 0, 0, 1, 1], [0, 1, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 0, 0, 1]], dtype=th.float32)


@pytest.mark.parametrize("name", list(SEQUENCE_ENCODERS))
def test_padded_steps_do_not_change_the_features(name):
    th.manual_seed(0)
    encoder = make_sequence_encoder(name, 3, 5, **SEQUENCE_ENCODERS[name])
    steps = th.randn(4, 5, 3)
    features = encoder(steps, MASK)
    assert features.shape == (4, 8) and th.isfinite(features).all()
    for padding in (th.randn(4, 5, 3) * 100.0, th.full((4, 5, 3), float("nan")), th.zeros(4, 5, 3)):
        changed = th.where(MASK.unsqueeze(-1) > 0.5, steps, padding)
        assert th.equal(encoder(changed, MASK), features)
    # but every step inside the episode counts (also the oldest one, only read through attention / recurrence)
    for row, first_valid in enumerate([3, 1, 0, 4]):
        changed = steps.clone()
        changed[row, first_valid] += 1.0
        difference = (encoder(changed, MASK) - features).abs().amax(dim=1)
        assert difference[row] > 1e-6
        assert th.all(difference[th.arange(4) != row] == 0)


def test_gru_runs_over_the_valid_suffix_from_a_zero_state():
    th.manual_seed(1)
    encoder = GRUSequenceEncoder(3, 5, hidden_dim=6)
    steps = th.randn(4, 5, 3)
    features = encoder(steps, MASK)
    for row, first_valid in enumerate([3, 1, 0, 4]):
        hidden = th.zeros(1, 6)
        for k in range(first_valid, 5):
            hidden = encoder.cell(steps[row : row + 1, k], hidden)
        th.testing.assert_close(features[row : row + 1], hidden)


def test_transformer_masks_the_padded_keys():
    """The zeroed padding still has a position embedding: only the key mask keeps it out of the valid steps' view."""
    th.manual_seed(3)
    encoder = TransformerSequenceEncoder(3, 5, model_dim=8, n_heads=2, n_layers=2)
    steps = th.randn(4, 5, 3)
    features = encoder(steps, MASK)
    with th.no_grad():
        encoder.position_embedding[:3] += th.randn(3, 8)  # positions 0-2: padding in rows 0 and 3 only
    changed = encoder(steps, MASK)
    assert th.equal(changed[[0, 3]], features[[0, 3]])
    assert (changed[[1, 2]] - features[[1, 2]]).abs().amax() > 1e-4


def test_transformer_is_causal_and_reads_positions():
    th.manual_seed(2)
    encoder = TransformerSequenceEncoder(3, 4, model_dim=8, n_heads=2, n_layers=2)
    steps = th.randn(2, 4, 3)
    mask = th.ones(2, 4)
    # the same step contents in another order give other features (learned positions, not a bag of steps)
    assert not th.allclose(encoder(steps, mask), encoder(steps.flip(1), mask))
    # every step but the last is padding: each padded row attends only to itself, so nothing turns into NaN
    only_last = th.tensor([[0.0, 0.0, 0.0, 1.0]])
    assert th.isfinite(encoder(th.randn(1, 4, 3), only_last)).all()


def test_flatten_encoder_is_the_masked_window_and_its_mask():
    encoder = FlattenSequenceEncoder(3, 5)
    steps = th.randn(4, 5, 3)
    expected = th.cat([(steps * MASK.unsqueeze(-1)).flatten(1), MASK], dim=1)
    assert encoder.features_dim == 20
    th.testing.assert_close(encoder(steps, MASK), expected)


def test_bad_encoder_arguments():
    with pytest.raises(ValueError, match="Unknown sequence encoder 'lstm'"):
        make_sequence_encoder("lstm", 3, 4)
    with pytest.raises(ValueError, match="n_heads must divide model_dim"):
        make_sequence_encoder("transformer", 3, 4, model_dim=10, n_heads=3)
    with pytest.raises(ValueError, match="Bad arguments"):
        make_sequence_encoder("gru", 3, 4, width=8)
    with pytest.raises(ValueError, match=r"expects steps \(B, 4, 3\)"):
        make_sequence_encoder("gru", 3, 4)(th.zeros(2, 5, 3), th.ones(2, 5))


# ---------------------------------------------------------------------------------------------- HistoryWrapper
def hand_built_window(observations: list, actions: list, length: int, action_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Steps (o_{t-L+1+k}, a_{t-L+k}) of the window ending at the last observation, zero before the episode start."""
    t = len(observations) - 1
    obs_dim = len(observations[0])
    steps, mask = [], []
    for k in range(length):
        index = t - length + 1 + k
        if index < 0:
            steps.append(np.zeros(obs_dim + action_dim))
            mask.append(0.0)
        else:
            previous = actions[index - 1] if index >= 1 else np.zeros(action_dim)
            steps.append(np.concatenate([observations[index], previous]))
            mask.append(1.0)
    return np.array(steps), np.array(mask)


class RecordObservations(gym.Wrapper):
    """Keeps the inner env's observations of the current episode (below HistoryWrapper)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.observations = [obs]
        return obs, info

    def step(self, action):
        obs, *rest = self.env.step(action)
        self.observations.append(obs)
        return (obs, *rest)


@pytest.mark.parametrize("env_id", ["PendulumNoVel-v1", "HalfCheetahNoVel-v5"])
def test_extractor_undoes_the_history_wrapper_layout(env_id):
    length = 3
    recorder = RecordObservations(gym.make(env_id))
    obs_dim, action_dim = recorder.observation_space.shape[0], recorder.action_space.shape[0]
    env = HistoryWrapper(recorder, horizon=length)
    assert history_wrapper_layout(env.observation_space, length) == (obs_dim, action_dim)  # inferred from the bounds
    extractor = HistoryWrapperExtractor(env.observation_space, history_length=length, encoder="gru")
    assert (extractor.obs_dim, extractor.action_dim) == (obs_dim, action_dim)

    env.action_space.seed(0)
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        actions: list = []
        for t in range(5):
            steps, mask = extractor.window(th.as_tensor(obs[None], dtype=th.float32))
            expected_steps, expected_mask = hand_built_window(recorder.observations, actions, length, action_dim)
            np.testing.assert_allclose(steps[0].numpy(), expected_steps, rtol=1e-6)
            np.testing.assert_array_equal(mask[0].numpy(), expected_mask)
            assert mask[0].sum() == min(t + 1, length)
            actions.append(env.action_space.sample())
            obs, *_ = env.step(actions[-1])


def test_history_wrapper_layout_errors():
    env = HistoryWrapper(gym.make("PendulumNoVel-v1"), horizon=4)
    with pytest.raises(ValueError, match="not rl-zoo3's HistoryWrapper"):
        history_wrapper_layout(env.observation_space, 3)
    with pytest.raises(ValueError, match="action_dim=2 does not fit"):
        history_wrapper_layout(env.observation_space, 4, action_dim=2)
    # observation and action bounds alike: the split cannot be read from the bounds
    box = gym.spaces.Box(-1.0, 1.0, (12,))
    with pytest.raises(ValueError, match="pass action_dim"):
        history_wrapper_layout(box, 4)
    assert history_wrapper_layout(box, 4, action_dim=1) == (2, 1)


def test_sac_with_history_extractors_learns_saves_and_loads(tmp_path):
    env = HistoryWrapper(gym.make("PendulumNoVel-v1"), horizon=3)
    for name, encoder_kwargs in SEQUENCE_ENCODERS.items():
        policy_kwargs = dict(
            net_arch=[16],
            features_extractor_class=HistoryWrapperExtractor,
            features_extractor_kwargs=dict(history_length=3, encoder=name, encoder_kwargs=encoder_kwargs),
        )
        model = SAC("MlpPolicy", env, learning_starts=50, batch_size=16, policy_kwargs=policy_kwargs, seed=0)
        model.learn(150)
        assert isinstance(model.policy.actor.features_extractor.encoder, GRUSequenceEncoder | TransformerSequenceEncoder)
        model.save(tmp_path / name)
        loaded = SAC.load(tmp_path / name, device="cpu")
        for key, value in model.policy.state_dict().items():
            assert th.equal(value, loaded.policy.state_dict()[key]), key
        obs = np.stack([env.observation_space.sample() for _ in range(4)])
        np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("name", ["sac_gru", "sac_transformer"])
def test_benchmark_configs_name_the_extractor(name):
    config = yaml.safe_load((BENCHMARK_CONFIGS / f"{name}.yml").read_text())
    history = yaml.safe_load((BENCHMARK_CONFIGS / "sac_history.yml").read_text())
    for env_id in ("Pendulum-v1", "PendulumNoVel-v1", "HalfCheetahNoVel-v5", "Walker2dNoVel-v5", "default"):
        entry = dict(config[env_id])
        # rl-zoo3 eval()s policy_kwargs in its exp_manager module
        policy_kwargs = eval(entry.pop("policy_kwargs"), vars(rl_zoo3.exp_manager))
        assert policy_kwargs["features_extractor_class"] is HistoryWrapperExtractor
        assert policy_kwargs["features_extractor_kwargs"] == dict(history_length=4, encoder=name.split("_")[1])
        assert entry == history[env_id]  # the same SAC settings and window as the MLP history baseline
    assert history["HalfCheetahNoVel-v5"]["env_wrapper"] == [{"rl_zoo3.wrappers.HistoryWrapper": {"horizon": 4}}]


def test_sac_gru_config_trains_through_the_launcher(tmp_path):
    command = [
        sys.executable, "-m", "sb3_epr.zoo", "train", "--algo", "sac", "--env", "PendulumNoVel-v1",
        "--conf-file", str(BENCHMARK_CONFIGS / "sac_gru.yml"), "-n", "120", "--eval-freq", "100",
        "--eval-episodes", "1", "-f", str(tmp_path), "--num-threads", "1", "--verbose", "0",
        "-params", "learning_starts:60", "batch_size:16",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    model = SAC.load(tmp_path / "sac" / "PendulumNoVel-v1_1" / "PendulumNoVel-v1.zip", device="cpu")
    extractor = model.policy.critic.features_extractor
    assert isinstance(extractor, HistoryWrapperExtractor) and isinstance(extractor.encoder, GRUSequenceEncoder)
    assert (extractor.obs_dim, extractor.action_dim, extractor.history_length) == (3, 1, 4)


# ---------------------------------------------------------------------------------------------- EPR's f
def test_window_steps_splits_the_flat_window():
    length, features, action_dim = 3, 2, 1
    # [features (L*F) | actions a_{t-2}, a_{t-1} | mask | a_t] with distinct values
    flat = th.arange(3 * 2 + 2 * 1 + 3 + 1, dtype=th.float32).unsqueeze(0)
    steps, mask, actions = window_steps(flat, length, features, action_dim)
    expected = th.tensor([[[0.0, 1.0, 0.0], [2.0, 3.0, 6.0], [4.0, 5.0, 7.0]]])
    assert th.equal(steps, expected)
    assert th.equal(mask, th.tensor([[8.0, 9.0, 10.0]])) and th.equal(actions, th.tensor([[11.0]]))
    steps, mask, actions = window_steps(th.arange(3.0).unsqueeze(0), 1, 2, 1)  # L = 1: no mask, no actions between
    assert th.equal(steps, th.tensor([[[0.0, 1.0, 0.0]]])) and th.equal(mask, th.ones(1, 1))
    with pytest.raises(ValueError, match="flat window of size 12"):
        window_steps(flat[:, :-1], length, features, action_dim)


def test_default_f_is_the_mlp_over_the_window(small_kwargs):
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=3, **small_kwargs)
    # EPR's default: three critic heads, each with its own f, the MLP over the window
    per_head = model.policy.history_encoder
    assert isinstance(per_head, EncoderPerHead) and model.policy.history_encoder_arch == "mlp"
    assert len(per_head.encoders) == model.policy.n_critics == 3
    for f in per_head.encoders:
        assert isinstance(f, th.nn.Sequential)
        # 3 observations (3), the 2 actions between them, the mask (3), and a_t
        assert f[0].in_features == 3 * 3 + 2 * 1 + 3 + 1
    assert per_head.encoders[0][0].weight.data_ptr() != per_head.encoders[1][0].weight.data_ptr()
    small_kwargs["policy_kwargs"]["encoder_per_head"] = False  # the paper's f, shared by the heads
    shared = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=3, **small_kwargs).policy.history_encoder
    assert isinstance(shared, th.nn.Sequential) and shared[0].in_features == 3 * 3 + 2 * 1 + 3 + 1
    with pytest.raises(ValueError, match=r"history_encoder must be one of \['mlp', 'gru', 'transformer'\]"):
        EPR("MlpPolicy", "PendulumNoVel-v1", policy_kwargs=dict(history_encoder="lstm"))
    with pytest.raises(ValueError, match="history_encoder_kwargs"):
        EPR("MlpPolicy", "PendulumNoVel-v1", policy_kwargs=dict(history_encoder_kwargs=dict(hidden_dim=8)))


@pytest.mark.parametrize("name", list(SEQUENCE_ENCODERS))
def test_epr_with_a_sequence_encoder_learns_saves_loads_and_predicts(small_kwargs, tmp_path, name, act_alike):
    small_kwargs["policy_kwargs"].update(history_encoder=name, history_encoder_kwargs=SEQUENCE_ENCODERS[name])
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=3, seed=0, **small_kwargs)
    policy = model.policy
    # EPR's default: an f per critic head (f_1, f_2, f_3), each a sequence encoder and its head
    assert isinstance(policy.history_encoder, EncoderPerHead) and isinstance(policy.history_encoder_target, EncoderPerHead)
    heads, target_heads = policy.history_encoder.encoders, policy.history_encoder_target.encoders
    assert len(heads) == len(target_heads) == 3 and all(isinstance(f, WindowEmbedding) for f in [*heads, *target_heads])
    assert all(f.head[0].in_features == 8 + 1 for f in heads)  # the encoder's features and a_t: no L-wide input
    before = [{k: v.clone() for k, v in f.encoder.state_dict().items()} for f in heads]
    model.learn(200)
    # each f's sequence encoder is trained (by eq. 18 and the critic), and its target follows
    for f, target, start in zip(heads, target_heads, before, strict=True):
        assert any(not th.equal(v, f.encoder.state_dict()[k]) for k, v in start.items())
        assert any(not th.equal(v, target.encoder.state_dict()[k]) for k, v in start.items())

    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model", env=gym.make("PendulumNoVel-v1"), device="cpu")
    assert loaded.policy.history_encoder_arch == name and loaded.policy.history_encoder_kwargs == SEQUENCE_ENCODERS[name]
    state = loaded.policy.state_dict()
    assert state.keys() == policy.state_dict().keys()
    for key, value in policy.state_dict().items():
        assert th.equal(value, state[key]), key

    state_a, obs = act_alike(model, loaded, "PendulumNoVel-v1", 6, seed=3)
    np.testing.assert_array_equal(state_a.history_mask, np.ones((1, 3)))
    # a state produced by one model continues in the other
    action_c, _ = loaded.predict(obs, state=state_a, episode_start=np.array([False]), deterministic=True)
    action_d, _ = model.predict(obs, state=state_a, episode_start=np.array([False]), deterministic=True)
    np.testing.assert_array_equal(action_c, action_d)
    loaded.learn(100)  # learning continues after load
    assert loaded.num_timesteps == 100
