"""
Faults that could corrupt a run, crash it late or hang it: optimize_memory_usage across runs, huge and NaN
inputs, a dying SubprocVecEnv worker, mismatched replay buffers, killed saves, and damaged files.
"""

import json
import multiprocessing
import os
import pathlib
import shutil
import signal
import tempfile
import time
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_epr import EPR
from sb3_epr.common.vec_env import SubprocWorkerError

def _pendulum_env(seed: int = 1) -> DummyVecEnv:
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    env.seed(seed)
    return env


def _transitions(model: EPR) -> dict[str, np.ndarray]:
    """Every stored transition of the model's buffer, in storage order: o_t, o_{t+1}, done (terminated), reward."""
    buffer = model.replay_buffer
    positions = np.sort(buffer.valid_positions())
    samples = buffer.samples_at(positions, np.zeros(len(positions), dtype=int))
    return dict(
        obs=samples.observations[:, -1].numpy(),
        next_obs=samples.next_observations[:, -1].numpy(),
        dones=samples.dones.numpy(),
        rewards=samples.rewards.numpy(),
    )


def _assert_same_transitions(a: EPR, b: EPR) -> None:
    ta, tb = _transitions(a), _transitions(b)
    for key in ta:
        np.testing.assert_array_equal(ta[key], tb[key], err_msg=key)


# ---------------------------------------------------------------------- optimize_memory_usage across learn() calls
def _twins(small_kwargs, **kwargs) -> tuple[EPR, EPR]:
    """The same run with and without optimize_memory_usage (random actions only: no update changes the actions)."""
    options = {**small_kwargs, "learning_starts": 10_000, "seed": 0, "history_length": 2, **kwargs}
    return tuple(  # type: ignore[return-value]
        EPR("MlpPolicy", _pendulum_env(), optimize_memory_usage=optimize, **options) for optimize in (True, False)
    )


def test_optimize_memory_usage_is_exact_across_learn_calls(small_kwargs):
    optimized, plain = _twins(small_kwargs)
    for model in (optimized, plain):
        model.learn(300)
        model.learn(100)  # the env is reset: the episode in the buffer is cut at step 300
    _assert_same_transitions(optimized, plain)
    # the cut step bootstraps from its true next observation (a truncation, not a termination)
    assert _transitions(optimized)["dones"][299] == 0


def test_optimize_memory_usage_is_exact_across_save_and_resume(small_kwargs, tmp_path):
    models = []
    for index, model in enumerate(_twins(small_kwargs)):
        model.learn(250)
        model.save(tmp_path / f"model{index}")
        model.save_replay_buffer(tmp_path / f"buffer{index}")
        loaded = EPR.load(tmp_path / f"model{index}", env=_pendulum_env(seed=2))
        loaded.load_replay_buffer(tmp_path / f"buffer{index}")
        loaded.learn(100, reset_num_timesteps=False)  # the env is reset after load: the stored episode is cut
        models.append(loaded)
    _assert_same_transitions(*models)
    assert models[0].replay_buffer.size() == 350


# ---------------------------------------------------------------------- huge and NaN inputs
class Scaled(gym.ObservationWrapper):
    """Pendulum with its observations multiplied by ``scale`` in ``dtype``, from step ``start`` on (0: also at reset)."""

    def __init__(self, env: gym.Env, scale: float, dtype: type = np.float32, start: int = 0):
        super().__init__(env)
        self.scale, self.dtype, self.start, self.steps = scale, dtype, start, 0
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), dtype)

    def reset(self, **kwargs):
        self.steps = 0
        return super().reset(**kwargs)

    def step(self, action):
        self.steps += 1
        return super().step(action)

    def observation(self, observation):
        scale = self.scale if self.steps >= self.start else 1.0
        return (observation.astype(np.float64) * scale).astype(self.dtype)


@pytest.mark.parametrize("start, where", [(0, "reset observation"), (20, "observation")])
def test_values_beyond_float32_are_refused(small_kwargs, start, where):
    model = EPR("MlpPolicy", Scaled(gym.make("Pendulum-v1"), 1e39, np.float64, start=start), **small_kwargs)
    with pytest.raises(ValueError, match=rf"{where} 'obs' from env index \[0\] holds values beyond float32"):
        model.learn(60)
    assert model.replay_buffer.size() <= start


def test_nan_reset_observation_is_refused(small_kwargs):
    model = EPR("MlpPolicy", Scaled(gym.make("Pendulum-v1"), np.nan), **small_kwargs)
    with pytest.raises(ValueError, match=r"reset observation 'obs' from env index \[0\] contains NaN"):
        model.learn(10)
    assert model.replay_buffer.size() == 0


def test_non_finite_losses_stop_with_the_last_finite_parameters(small_kwargs, tmp_path):
    # observations of 1e20: eq. 18 of one f shared by the heads overflows at the first update (with an f per head
    # the losses stay finite, about 1e36, at any float32 scale)
    small_kwargs["policy_kwargs"]["encoder_per_head"] = False
    model = EPR("MlpPolicy", Scaled(gym.make("Pendulum-v1"), 1e20), seed=0, **small_kwargs)
    start = {name: value.clone() for name, value in model.policy.state_dict().items()}
    with pytest.raises(FloatingPointError, match=r"train/\w+_loss became (nan|inf) at update 1\b"):
        model.learn(200)
    assert model.num_updates == 0
    for name, value in model.policy.state_dict().items():
        assert th.equal(value, start[name]), name
    model.save(tmp_path / "model")
    loaded = EPR.load(tmp_path / "model")
    assert all(th.isfinite(p).all() for p in loaded.policy.parameters())


def test_non_finite_update_restores_parameters_and_optimizer_states(small_kwargs):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    model.learn(80)  # 30 updates: Adam's states exist
    before = {name: value.clone() for name, value in model.policy.state_dict().items()}
    optimizers = [model.policy.model_optimizer, model.policy.critic_optimizer, model.actor.optimizer]
    states_before = [{k: v.clone() for k, v in optimizer.state_dict()["state"][0].items()} for optimizer in optimizers]
    clean = model.replay_buffer.observations[:80].copy()
    model.replay_buffer.observations[:80] = np.nan  # written behind the buffer's checks
    with pytest.raises(FloatingPointError, match=r"(became nan|received NaN or inf) at update 31\b"):
        model.train(gradient_steps=3, batch_size=32)
    assert model.num_updates == 30
    assert all(th.equal(value, before[name]) for name, value in model.policy.state_dict().items())
    for optimizer, state in zip(optimizers, states_before, strict=True):
        assert all(th.equal(optimizer.state_dict()["state"][0][k], v) for k, v in state.items())
    model.replay_buffer.observations[:80] = clean
    model.train(gradient_steps=3, batch_size=32)  # training goes on from the restored state
    assert model.num_updates == 33


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(gamma=float("nan")), "gamma"),
        (dict(gamma=1.5), r"gamma must be in \[0, 1\]"),
        (dict(energy_lambda=float("nan")), "energy_lambda"),
        (dict(normalization_coef=float("nan")), "normalization_coef"),
        (dict(tau=float("inf")), "tau"),
        (dict(learning_rate=float("nan")), "learning_rate"),
        (dict(target_entropy=float("nan")), "target_entropy"),
    ],
)
def test_non_finite_hyper_parameters_are_refused(kwargs, name):
    with pytest.raises(ValueError, match=name):
        EPR("MlpPolicy", "Pendulum-v1", **kwargs)


def test_huge_rewards_warn_with_vec_normalize(small_kwargs):
    env = gym.wrappers.TransformReward(gym.make("Pendulum-v1"), lambda reward: reward * 1e12)
    model = EPR("MlpPolicy", env, **small_kwargs)
    with pytest.warns(UserWarning, match="VecNormalize"):
        model.learn(5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(5)  # once per model


# ---------------------------------------------------------------------- a dying SubprocVecEnv worker
def _crashing_env(crash_at: int):
    """A Pendulum whose env raises at step ``crash_at`` (the class is local: cloudpickle sends it by value)."""

    class Crashing(gym.Wrapper):
        def __init__(self):
            super().__init__(gym.make("Pendulum-v1"))
            self.n_steps = 0

        def step(self, action):
            self.n_steps += 1
            if self.n_steps == crash_at:
                raise RuntimeError("the env crashed")
            return super().step(action)

    return Crashing()


@pytest.mark.parametrize("start_method", ["fork", "forkserver"])
def test_dead_subproc_worker_raises_a_clear_error(small_kwargs, start_method):
    env = SubprocVecEnv([lambda: gym.make("Pendulum-v1"), lambda: _crashing_env(30)], start_method=start_method)
    model = EPR("MlpPolicy", env, **small_kwargs)
    start = time.monotonic()
    with pytest.raises(SubprocWorkerError, match=r"env index 1 died: it exited with code 1"):
        model.learn(200)
    assert time.monotonic() - start < 15
    assert not any(process.is_alive() for process in env.processes)  # no worker left running
    start = time.monotonic()
    env.close()
    assert time.monotonic() - start < 1


class KillWorker(BaseCallback):
    """Kill a worker process of the training SubprocVecEnv with SIGKILL at a given step (as the OOM killer would)."""

    def __init__(self, index: int, at_step: int):
        super().__init__()
        self.index, self.at_step = index, at_step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at_step:
            os.kill(self.training_env.processes[self.index].pid, signal.SIGKILL)
        return True


def test_killed_subproc_worker_raises_a_clear_error(small_kwargs):
    env = SubprocVecEnv([lambda: gym.make("Pendulum-v1")] * 2, start_method="fork")
    model = EPR("MlpPolicy", env, **small_kwargs)
    with pytest.raises(SubprocWorkerError, match=r"env index 0 died: it was killed by signal SIGKILL"):
        model.learn(200, callback=KillWorker(index=0, at_step=20))
    assert not any(process.is_alive() for process in env.processes)
    env.close()


# ---------------------------------------------------------------------- mismatched replay buffers
def test_mismatched_replay_buffers_are_refused(small_kwargs, tmp_path):
    source = EPR("MlpPolicy", "Pendulum-v1", history_length=2, **small_kwargs)
    source.learn(20)
    source.save_replay_buffer(tmp_path / "L2")
    two_envs = EPR("MlpPolicy", DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2), history_length=2, **small_kwargs)
    two_envs.learn(20)
    two_envs.save_replay_buffer(tmp_path / "two_envs")
    other_obs = EPR("MlpPolicy", "MountainCarContinuous-v0", history_length=2, **small_kwargs)
    other_obs.save_replay_buffer(tmp_path / "other_obs")
    sac = SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, buffer_size=100)
    sac.learn(20)
    sac.save_replay_buffer(tmp_path / "sac")

    model = EPR("MlpPolicy", "Pendulum-v1", history_length=2, **small_kwargs)
    buffer = model.replay_buffer
    cases = [
        ("L2", dict(history_length=3), r"windows of 2 steps, the model's history_length is 3"),
        ("two_envs", {}, r"filled by 2 envs, the model's env has 1"),
        ("other_obs", {}, r"observation space .* does not match"),
        ("sac", {}, r"ReplayBuffer; EPR needs a HistoryReplayBuffer.*learn_offline"),
    ]
    for name, kwargs, message in cases:
        target = model if not kwargs else EPR("MlpPolicy", "Pendulum-v1", **{**small_kwargs, **kwargs})
        kept = target.replay_buffer
        with pytest.raises((ValueError, TypeError), match=message):
            target.load_replay_buffer(tmp_path / f"{name}.pkl")
        assert target.replay_buffer is kept  # the model keeps its buffer
    model.load_replay_buffer(tmp_path / "L2.pkl")  # a buffer that fits is accepted
    assert model.replay_buffer is not buffer and model.replay_buffer.size() == 20


# ---------------------------------------------------------------------- killed saves, permissions, links
def _save_forever(model: EPR, model_path: pathlib.Path, buffer_path: pathlib.Path) -> None:
    """The body of the process that is killed: save the model and its buffer again and again."""
    while True:
        model.save(model_path)
        model.save_replay_buffer(buffer_path)


def _temporaries(folder: pathlib.Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_kill_during_save_keeps_the_old_files_and_leaves_no_temporary(small_kwargs, tmp_path):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, buffer_size=300_000, **small_kwargs)
    model.learn(300)  # a buffer pickle of some MB: it takes a while to write
    model_path, buffer_path = tmp_path / "model.zip", tmp_path / "buffer.pkl"
    model.save(model_path)
    model.save_replay_buffer(buffer_path)
    rng = np.random.default_rng(0)
    left_behind = 0
    for _ in range(4):
        # a forked copy of this process (it already imported torch: no start-up cost), killed with SIGKILL
        saver = multiprocessing.get_context("fork").Process(target=_save_forever, args=(model, model_path, buffer_path))
        saver.start()
        time.sleep(float(rng.uniform(0.1, 0.4)))
        os.kill(saver.pid, signal.SIGKILL)
        saver.join()
        assert saver.exitcode == -signal.SIGKILL
        left_behind += len(_temporaries(tmp_path))
        loaded = EPR.load(model_path)  # the old file (or a completely new one)
        loaded.load_replay_buffer(buffer_path)
        assert loaded.replay_buffer.size() == 300
    assert left_behind > 0  # the kills did land in saves
    model.save(model_path)
    model.save_replay_buffer(buffer_path)
    assert _temporaries(tmp_path) == []


def _try_saves(algos: dict[str, object], folder: pathlib.Path) -> None:
    """In a forked child (as an unprivileged user when the tests run as root): save each algo over its read-only
    file; the exit code has one bit per algo that was refused."""
    if os.getuid() == 0:
        os.setgid(65534)
        os.setuid(65534)  # root may write any file: test as "nobody"
    refused = 0
    for bit, (name, algo) in enumerate(algos.items()):
        try:
            algo.save(folder / name)  # type: ignore[attr-defined]
        except PermissionError:
            refused |= 1 << bit
    os._exit(refused)


def test_save_over_a_read_only_file_is_refused_as_sb3_does(small_kwargs):
    algos = {"sac.zip": SAC("MlpPolicy", "Pendulum-v1"), "epr.zip": EPR("MlpPolicy", "Pendulum-v1", **small_kwargs)}
    folder = pathlib.Path(tempfile.mkdtemp(prefix="epr_read_only_"))
    try:
        os.chmod(folder, 0o777)  # the folder is writable by everyone, the files by nobody
        for name in algos:
            (folder / name).write_bytes(b"old")
            os.chmod(folder / name, 0o444)
        child = multiprocessing.get_context("fork").Process(target=_try_saves, args=(algos, folder))
        child.start()
        child.join()
        assert child.exitcode == 0b11  # SB3 refuses (open() fails), and so does EPR
        assert all((folder / name).read_bytes() == b"old" for name in algos)
        assert _temporaries(folder) == []
    finally:
        shutil.rmtree(folder)


def test_save_writes_through_a_symbolic_link(small_kwargs, tmp_path):
    model = EPR("MlpPolicy", "Pendulum-v1", **small_kwargs)
    (tmp_path / "store").mkdir()
    target = tmp_path / "store" / "model.zip"
    target.write_bytes(b"old")
    link = tmp_path / "latest.zip"
    link.symlink_to(target)
    model.save(link)
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert zipfile.is_zipfile(target)
    EPR.load(link)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    (tmp_path / "buffer_link.pkl").symlink_to(tmp_path / "buffer.pkl")
    model.save_replay_buffer(tmp_path / "buffer_link.pkl")
    assert (tmp_path / "buffer_link.pkl").is_symlink()


# ---------------------------------------------------------------------- small unclear messages
def _rewrite(source: pathlib.Path, target: pathlib.Path, change) -> None:
    with zipfile.ZipFile(source) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    change(members)
    with zipfile.ZipFile(target, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def test_damaged_files_and_bad_arguments_name_the_field(small_kwargs, tmp_path):
    model = EPR("MlpPolicy", "Pendulum-v1", **small_kwargs)
    with pytest.raises(ValueError, match="path must name a file"):
        model.save("")
    model.save(tmp_path / "model.zip")

    def non_integer_history(members):
        data = json.loads(members["data"])
        data["history_length"] = "four"
        members["data"] = json.dumps(data).encode()

    _rewrite(tmp_path / "model.zip", tmp_path / "history.zip", non_integer_history)
    with pytest.raises(ValueError, match=r"'history_length' of its 'data' must be an integer, got 'four'"):
        EPR.load(tmp_path / "history.zip")
    _rewrite(tmp_path / "model.zip", tmp_path / "no_policy.zip", lambda members: members.pop("policy.pth"))
    with pytest.raises(ValueError, match=r"lacks \['policy.pth'\]"):
        EPR.load(tmp_path / "no_policy.zip")

    raw = bytearray((tmp_path / "model.zip").read_bytes())
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        info = archive.getinfo("policy.pth")
    offset = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.compress_size // 2
    raw[offset] ^= 0xFF
    (tmp_path / "corrupt.zip").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"damaged: its member 'policy.pth' fails its CRC check"):
        EPR.load(tmp_path / "corrupt.zip")

    with pytest.raises(ValueError, match="train_freq must be a positive integer"):
        EPR("MlpPolicy", "Pendulum-v1", train_freq=0)
    with pytest.raises(ValueError, match="train_freq must be a positive integer"):
        EPR("MlpPolicy", "Pendulum-v1", train_freq=(2, "epoch"))
    with pytest.raises(ValueError, match=r"ent_coef must be 'auto'.*got -1.0"):
        EPR("MlpPolicy", "Pendulum-v1", ent_coef=-1.0)
    with pytest.raises(ValueError, match=r"ent_coef must be 'auto'.*got 'auto_x'"):
        EPR("MlpPolicy", "Pendulum-v1", ent_coef="auto_x")
