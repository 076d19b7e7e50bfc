"""EPR runs with SB3's machinery: vec envs, train_freq, gradient_steps, VecNormalize, callbacks, logging, seeding."""

import gymnasium as gym
import numpy as np
import pytest
import rl_zoo3.import_envs  # noqa: F401  (PendulumNoVel-v1)
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_epr import EPR
from sb3_epr.common.buffers import HistoryReplayBuffer
from sb3_epr.common.history import HistoryState


@pytest.mark.parametrize("history_length", [1, 3])
def test_learn_and_evaluate(small_kwargs, history_length):
    model = EPR("MlpPolicy", "Pendulum-v1", history_length=history_length, seed=0, **small_kwargs)
    model.learn(200)
    assert model.num_updates == 150
    assert isinstance(model.replay_buffer, HistoryReplayBuffer)
    assert model.replay_buffer.history_length == history_length
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=1)
    assert np.isfinite(mean)


@pytest.mark.parametrize("vec_env_class", [DummyVecEnv, SubprocVecEnv])
def test_two_envs(small_kwargs, vec_env_class):
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0, vec_env_cls=vec_env_class)
    model = EPR("MlpPolicy", env, history_length=2, seed=0, **small_kwargs)
    model.learn(200)
    assert model.num_timesteps == 200
    assert model.replay_buffer.pos == 100  # both envs write the same slot
    actions, state = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2, 1) and state.history_mask.shape == (2, 2)
    env.close()


@pytest.mark.parametrize("train_freq", [4, (4, "step"), (1, "episode")])
def test_train_freq(small_kwargs, train_freq):
    small_kwargs["learning_starts"] = 0
    model = EPR("MlpPolicy", "Pendulum-v1", train_freq=train_freq, seed=0, **small_kwargs)
    model.learn(400)
    # one gradient step per rollout: 100 rollouts of 4 steps, or 2 episodes of 200 steps
    assert model.num_updates == (2 if train_freq == (1, "episode") else 100)


def test_gradient_steps_minus_one(small_kwargs):
    small_kwargs.update(learning_starts=0, gradient_steps=-1)
    model = EPR("MlpPolicy", "Pendulum-v1", train_freq=5, seed=0, **small_kwargs)
    model.learn(100)
    assert model.num_updates == 100


def test_vec_normalize(small_kwargs):
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0), norm_reward=True)
    model = EPR("MlpPolicy", env, history_length=2, seed=0, **small_kwargs)
    model.learn(200)
    # the buffer holds raw observations; samples are normalised with the running statistics
    raw = model.replay_buffer.observations[:200, 0]
    assert np.abs(raw).max() > 1.5  # Pendulum's angular velocity, unnormalised
    sample = model.replay_buffer.sample(64, env=env)
    obs = sample.observations[sample.history_mask.bool()]
    assert th.isfinite(obs).all() and obs.abs().max() <= env.clip_obs


def test_callbacks_and_progress_bar(small_kwargs, tmp_path):
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=1)
    eval_cb = EvalCallback(eval_env, eval_freq=100, n_eval_episodes=1, deterministic=True, log_path=str(tmp_path))
    ckpt_cb = CheckpointCallback(save_freq=100, save_path=str(tmp_path), save_replay_buffer=True)
    model = EPR("MlpPolicy", "Pendulum-v1", history_length=2, seed=0, **small_kwargs)
    model.learn(200, callback=[eval_cb, ckpt_cb], progress_bar=True)
    assert len(eval_cb.evaluations_results) == 2
    assert (tmp_path / "rl_model_200_steps.zip").exists()
    assert (tmp_path / "rl_model_replay_buffer_200_steps.pkl").exists()
    loaded = EPR.load(tmp_path / "rl_model_200_steps.zip")
    loaded.load_replay_buffer(tmp_path / "rl_model_replay_buffer_200_steps.pkl")
    assert loaded.replay_buffer.size() == 199  # SB3 calls the callback before storing the 200th transition


def test_logger_keys(small_kwargs, tmp_path):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, tensorboard_log=str(tmp_path), **small_kwargs)
    logger = configure(str(tmp_path / "csv"), ["csv", "tensorboard"])
    model.set_logger(logger)
    model.learn(400, log_interval=1)
    header = (tmp_path / "csv" / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("train/representation_loss", "train/critic_loss", "train/actor_loss", "train/ent_coef", "train/n_updates"):
        assert key in header
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "csv").iterdir())


def test_same_seed_same_actions_and_rewards(small_kwargs):
    def run():
        model = EPR("MlpPolicy", "Pendulum-v1", history_length=2, seed=3, **small_kwargs)
        model.learn(150)
        env = gym.make("Pendulum-v1")
        obs, _ = env.reset(seed=5)
        state, actions, rewards = None, [], []
        for _ in range(20):
            action, state = model.predict(obs, state=state, deterministic=False)
            obs, reward, *_ = env.step(action)
            actions.append(action)
            rewards.append(reward)
        return np.array(actions), np.array(rewards), model.replay_buffer.rewards[:150].copy()

    first, second = run(), run()
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)


def test_history_length_one_is_the_mdp_agent(small_kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", history_length=1, seed=0, **small_kwargs)
    # the actor and f read exactly the observation (no actions, no mask)
    assert model.policy.history_dim == 3
    obs = np.array([0.1, -0.2, 0.3], dtype=np.float32)
    fresh, _ = model.predict(obs, deterministic=True)
    _, state = model.predict(np.zeros(3, np.float32), deterministic=True)
    continued, _ = model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)
    np.testing.assert_allclose(fresh, continued, rtol=1e-6)


def test_predict_window_follows_the_episode(small_kwargs):
    model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=3, seed=0, **small_kwargs)
    env = gym.make("PendulumNoVel-v1")
    obs, _ = env.reset(seed=0)
    action, state = model.predict(obs, deterministic=True)
    assert isinstance(state, HistoryState)
    np.testing.assert_array_equal(state.history_mask, [[0, 0, 1]])
    obs2, *_ = env.step(action)
    _, state2 = model.predict(obs2, state=state, episode_start=np.array([False]), deterministic=True)
    np.testing.assert_array_equal(state2.history_mask, [[0, 1, 1]])
    np.testing.assert_allclose(state2.observations[0, 1], obs)
    np.testing.assert_allclose(state2.history_actions[0, -1], model.policy.scale_action(action), rtol=1e-5)
    # an episode start clears the window
    _, state3 = model.predict(obs2, state=state2, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_array_equal(state3.history_mask, [[0, 0, 1]])
    # history changes the action: same last observation, different windows
    a_fresh, _ = model.predict(obs2, deterministic=True)
    a_hist, _ = model.predict(obs2, state=state, episode_start=np.array([False]), deterministic=True)
    assert not np.allclose(a_fresh, a_hist)


def test_rollout_window_feeds_the_actor(small_kwargs):
    """While collecting, the actor reads the rolling window, which restarts at each episode."""
    small_kwargs["learning_starts"] = 0
    model = EPR("MlpPolicy", "Pendulum-v1", history_length=4, seed=0, **small_kwargs)
    model.learn(210)  # one full episode (200 steps) and 10 more
    window = model.rollout_window
    assert window is not None
    np.testing.assert_array_equal(window.history_mask, [[1, 1, 1, 1]])
    model.learn(2, reset_num_timesteps=True)
    np.testing.assert_array_equal(model.rollout_window.history_mask, [[0, 1, 1, 1]])
    # the buffer knows the reset: the first step after it starts an episode
    assert model.replay_buffer.episode_steps[210, 0] == 0


@pytest.mark.parametrize("random_action_prob", [0.0, 1.0])
def test_random_action_prob_one_is_uniform(small_kwargs, random_action_prob):
    small_kwargs["learning_starts"] = 0
    model = EPR("MlpPolicy", "Pendulum-v1", random_action_prob=random_action_prob, seed=0, **small_kwargs)
    model.learn(1)  # set up the window
    with th.no_grad():  # a policy that always pushes to the right: tanh(3 +- noise) ~ +1
        model.actor.mu.bias.fill_(3.0)
        model.actor.mu.weight.zero_()
    actions = np.array([model._sample_action(0)[0][0, 0] for _ in range(2000)])
    # chi-square of 8 equal bins of [-2, 2] against the uniform distribution
    counts, _ = np.histogram(actions, bins=8, range=(-2.0, 2.0))
    chi2 = float(((counts - 250.0) ** 2 / 250.0).sum())
    if random_action_prob == 1.0:
        assert chi2 < 24.3  # p > 0.001 with 7 degrees of freedom: uniform
    else:
        assert chi2 > 1000.0 and np.mean(actions > 1.0) > 0.9  # the policy's own actions: far from uniform


@pytest.mark.parametrize("critic_trains_encoder", [True, False])
def test_critic_gradient_reaches_f_only_when_asked(small_kwargs, critic_trains_encoder):
    small_kwargs["learning_starts"] = 0
    model = EPR("MlpPolicy", "Pendulum-v1", critic_trains_encoder=critic_trains_encoder, seed=0, **small_kwargs)
    model.learn(64)
    policy = model.policy
    # the gradient of eq. 18 alone on f, on the batch that train() draws next (same seed)
    np.random.seed(4)
    data = model.sample_batch(model.batch_size)
    history, _ = model.encode_windows(data)
    policy.zero_grad(set_to_none=True)
    model.representation_loss(policy.embed_history(history, data.actions), data.next_observations).backward()
    representation_grads = [p.grad.clone() for p in policy.history_encoder.parameters()]
    # one train() step: f's gradient is eq. 18's plus, in the joint form only, the critic's TD loss
    np.random.seed(4)
    model.train(gradient_steps=1, batch_size=model.batch_size)
    train_grads = [p.grad for p in policy.history_encoder.parameters()]
    same = all(th.allclose(a, b, rtol=1e-5, atol=1e-8) for a, b in zip(representation_grads, train_grads, strict=True))
    assert same != critic_trains_encoder
