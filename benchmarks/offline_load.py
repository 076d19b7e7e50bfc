"""
Load time of a 1M-transition offline dataset into EPR's history buffer: the vectorised load of
``EPR.load_offline_dataset`` against one ``HistoryReplayBuffer.add`` per transition (what ``learn_offline`` did
up to 0.3), side by side in one process, with Pendulum's and HalfCheetah's shapes.

The dataset is a dict of arrays (random values, 1000-step episodes cut by time-outs), as an ``.npz`` would give it.
Both paths read and check it the same way (:func:`sb3_epr.epr.offline.read_dataset`); they differ in how the
transitions reach the buffer. The two buffers are compared window by window on a sample, so the faster path is
also the same data. Prints a table and writes ``benchmarks/results/offline_load.json``.

    python -m benchmarks.offline_load
    python -m benchmarks.offline_load --transitions 100000 --out /tmp/offline_load.json   # a quick look
"""

import pathlib
import platform
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.protocol import arguments, print_table, write_json
from sb3_epr import EPR
from sb3_epr.common.buffers import HistoryReplayBuffer
from sb3_epr.epr.offline import read_dataset

RESULTS = pathlib.Path(__file__).parent / "results"
SHAPES = {"Pendulum-v1": (3, 1), "HalfCheetah-v5": (17, 6)}


def make_arrays(n: int, obs_dim: int, action_dim: int, episode_length: int = 1000) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(n, obs_dim)).astype(np.float32)
    return dict(
        observations=observations,
        next_observations=np.roll(observations, -1, axis=0),
        actions=rng.uniform(-1, 1, size=(n, action_dim)).astype(np.float32),
        rewards=rng.normal(size=n),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.arange(n) % episode_length == episode_length - 1,
    )


def load_one_add_per_transition(arrays: dict[str, Any], model: EPR) -> HistoryReplayBuffer:
    """The loader of sb3_epr <= 0.3: read and check, then ``buffer.add`` once per transition, in time order."""
    data = read_dataset(arrays)
    n = len(data["actions"])
    buffer = HistoryReplayBuffer(
        n, model.observation_space, model.action_space, device="cpu", history_length=model.history_length
    )
    scaled = model.policy.scale_action(data["actions"])
    obs, next_obs = data["observations"], data["next_observations"]
    rewards = data["rewards"].astype(np.float32)
    buffer.start_new_episodes()
    for t in range(n):
        done = bool(data["terminations"][t] or data["truncations"][t])
        infos = [{"TimeLimit.truncated": bool(data["truncations"][t] and not data["terminations"][t])}]
        step = slice(t, t + 1)
        buffer.add(obs[step], next_obs[step], scaled[step], rewards[step], np.array([done]), infos)
    return buffer


def same_windows(a: HistoryReplayBuffer, b: HistoryReplayBuffer, n_checked: int = 4096) -> bool:
    indices = np.random.default_rng(1).integers(0, a.size(), size=n_checked)
    envs = np.zeros(n_checked, dtype=int)
    left, right = a.samples_at(indices, envs), b.samples_at(indices, envs)
    return all(same_tensors(x, y) for x, y in zip(left, right, strict=True))


def same_tensors(x: th.Tensor | dict[str, th.Tensor], y: th.Tensor | dict[str, th.Tensor]) -> bool:
    """Whether two sampled fields (a tensor, or a dict of them for dict observations) are equal."""
    if isinstance(x, dict) or isinstance(y, dict):
        return isinstance(x, dict) and isinstance(y, dict) and x.keys() == y.keys() and all(th.equal(x[k], y[k]) for k in x)
    return th.equal(x, y)


def main() -> None:
    parser = arguments(__doc__, out=RESULTS / "offline_load.json")
    parser.add_argument("--transitions", type=int, default=1_000_000)
    parser.add_argument("--history-length", type=int, default=4)
    parser.add_argument("--envs", nargs="+", default=list(SHAPES))
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = []
    for env_id in args.envs:
        obs_dim, action_dim = SHAPES[env_id]
        arrays = make_arrays(args.transitions, obs_dim, action_dim)
        env = gym.make(env_id)
        model = EPR("MlpPolicy", env, history_length=args.history_length, buffer_size=2, seed=0)
        start = time.perf_counter()
        vectorised = model.load_offline_dataset(arrays)
        after = time.perf_counter() - start
        start = time.perf_counter()
        reference = load_one_add_per_transition(arrays, model)
        before = time.perf_counter() - start
        rows.append(
            dict(
                env=env_id,
                transitions=args.transitions,
                obs_dim=obs_dim,
                action_dim=action_dim,
                before_s=before,
                after_s=after,
                speedup=before / after,
                same_windows=same_windows(vectorised, reference),
            )
        )
    shown = [{**row, **{key: f"{row[key]:.3g}" for key in ("before_s", "after_s", "speedup")}} for row in rows]
    print_table(shown, ["env", "transitions", "before_s", "after_s", "speedup", "same_windows"], "offline dataset load")
    machine = dict(processor=platform.processor(), machine=platform.machine(), node=platform.node())
    write_json(args.out, dict(args=vars(args), machine=machine, rows=rows))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
