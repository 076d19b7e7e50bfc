"""
Offline EPR with a lower confidence bound (LCB, paper §3.1): datasets into a HistoryReplayBuffer, the rule for
when ``learn_offline`` may replace the model's buffer, and the out-of-distribution penalty step.

Accepted datasets (:func:`load_offline_buffer`):

* a Minari dataset, as a ``minari.MinariDataset`` or as the id of a dataset stored locally (never downloaded);
* a replay buffer saved with ``model.save_replay_buffer(path)`` (SB3's ``ReplayBuffer`` or a
  ``HistoryReplayBuffer``), as the path of its pickle;
* a dict, or the path of an ``.npz``, of arrays ``observations``, ``actions``, ``rewards``, ``terminations``,
  ``truncations`` (actions in the env's units). ``next_observations`` is optional: without it, ``observations``
  must follow Minari's layout, each episode's T steps being followed by its final observation (N + number of
  episodes rows in all);
* D4RL's layout: ``observations`` with one row per transition, ``actions``, ``rewards``, ``terminals``,
  ``timeouts`` and no ``next_observations``. The next observation is the next row. As D4RL's
  ``qlearning_dataset`` does, a transition whose episode is cut there (``timeouts``, and the last row) has no
  successor row and is dropped; a terminal transition is kept with ``done = 1`` (its next row, the next
  episode's first observation, is what D4RL pairs it with). The number dropped is logged.

The transitions go into the buffer in time order with one vectorised call
(:meth:`~sb3_epr.common.buffers.HistoryReplayBuffer.add_transitions`), with the episode boundaries of the data,
so the history windows (and their masks) are built exactly as online. What a buffer must fit is a
:class:`BufferSpec`, which the algorithm gives (this module never imports it).
"""

import logging
import pathlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl

from sb3_epr.common.bonus import EllipticalBonus
from sb3_epr.common.buffers import HistoryReplayBuffer, HistoryReplayBufferSamples
from sb3_epr.epr.losses import soft_q_loss
from sb3_epr.epr.policies import EPRPolicy

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")
D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
logger = logging.getLogger(__name__)
Obs = np.ndarray | dict[str, np.ndarray]


def _take(obs: Obs, index: Any) -> Obs:
    return {key: value[index] for key, value in obs.items()} if isinstance(obs, dict) else obs[index]


def _n_rows(obs: Obs) -> int:
    if isinstance(obs, dict):
        lengths = {len(value) for value in obs.values()}
        if len(lengths) != 1:
            raise ValueError(f"The observation keys of the dataset have different lengths: {sorted(lengths)}")
        return lengths.pop()
    return len(obs)


def _check_finite(name: str, value: Obs) -> None:
    items = value.items() if isinstance(value, dict) else [("", value)]
    for key, array in items:
        array = np.asarray(array)
        if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
            first = int(np.argwhere(~np.isfinite(array.reshape(len(array), -1)))[0, 0])
            label = f"{name}['{key}']" if key else name
            raise ValueError(f"The dataset's {label} contains NaN or inf (first at transition {first}); clean it first")


def _check_obs_space(obs: Obs, space: spaces.Space, what: str) -> None:
    if isinstance(space, spaces.Dict):
        if not isinstance(obs, dict) or set(obs) != set(space.spaces):
            keys = sorted(obs) if isinstance(obs, dict) else "an array"
            raise ValueError(f"{what}: the observations have keys {keys}, the model's Dict space {sorted(space.spaces)}")
        for key, sub_space in space.spaces.items():
            _check_obs_space(obs[key], sub_space, f"{what} (key '{key}')")
        return
    if isinstance(obs, dict):
        raise ValueError(f"{what}: the observations are a dict {sorted(obs)}, the model's observation space is {space}")
    if tuple(obs.shape[1:]) != tuple(space.shape or ()):
        raise ValueError(
            f"{what}: observations of shape {tuple(obs.shape[1:])} do not match the model's observation space {space}"
        )


def _check_space_match(dataset_space: spaces.Space | None, model_space: spaces.Space, name: str) -> None:
    """A dataset that declares its spaces (Minari, SB3 buffer) must declare the model's."""
    if dataset_space is None:
        return
    same = type(dataset_space) is type(model_space) and getattr(dataset_space, "shape", None) == model_space.shape
    if same and isinstance(model_space, spaces.Box):
        assert isinstance(dataset_space, spaces.Box)
        same = bool(np.allclose(dataset_space.low, model_space.low) and np.allclose(dataset_space.high, model_space.high))
    if not same:
        raise ValueError(f"The dataset's {name} space {dataset_space} does not match the model's {model_space}")


# ---------------------------------------------------------------------- readers: everything to one layout
def _from_d4rl(data: dict[str, Any]) -> dict[str, Any]:
    """D4RL's layout (one observation row per transition, terminals, timeouts) to the next-row transitions."""
    n_steps = len(np.asarray(data["actions"]))
    observations = data["observations"]
    if _n_rows(observations) != n_steps:
        raise ValueError(
            f"D4RL layout: observations must have one row per transition ({n_steps}), got {_n_rows(observations)}"
        )
    terminals = np.asarray(data["terminals"]).astype(bool).reshape(-1)
    timeouts = np.asarray(data["timeouts"]).astype(bool).reshape(-1)
    for name, value in (("terminals", terminals), ("timeouts", timeouts)):
        if len(value) != n_steps:
            raise ValueError(f"The dataset has {n_steps} actions but {len(value)} {name}")
    # Kept: the rows that have a successor row in their episode, and the terminal ones (as qlearning_dataset)
    keep = ~timeouts | terminals
    keep[-1] = bool(terminals[-1])
    index = np.flatnonzero(keep)
    if keep[-1]:  # a terminal last row has no next row at all: it pairs with itself (done = 1, never bootstrapped)
        next_index = np.minimum(index + 1, n_steps - 1)
    else:
        next_index = index + 1
    n_dropped = n_steps - len(index)
    if len(index) == 0:
        raise ValueError("The D4RL dataset has no transition with a successor row")
    terminations = terminals[index]
    # An episode also ends where the next kept row is not the next row (a dropped time-out in between)
    cut = np.concatenate([index[1:] != index[:-1] + 1, [True]]) & ~terminations
    arrays = _from_arrays(
        dict(
            observations=_take(observations, index),
            next_observations=_take(observations, next_index),
            actions=np.asarray(data["actions"])[index],
            rewards=np.asarray(data["rewards"]).reshape(-1)[index],
            terminations=terminations,
            truncations=cut,
        )
    )
    arrays["n_dropped"] = n_dropped
    logger.info("D4RL dataset: dropped %d of %d transitions without a successor row", n_dropped, n_steps)
    return arrays


def _from_arrays(data: dict[str, Any]) -> dict[str, Any]:
    """Check a dict of arrays; return obs, next_obs, actions (env units), rewards, terminations, truncations."""
    is_d4rl = "next_observations" not in data and "terminations" not in data and all(k in data for k in D4RL_KEYS)
    if is_d4rl:
        return _from_d4rl(data)
    missing = [key for key in REQUIRED_KEYS if key not in data]
    if missing:
        raise ValueError(
            f"The offline dataset is missing the key(s) {missing}; it needs {list(REQUIRED_KEYS)} "
            f"(or D4RL's {list(D4RL_KEYS)})"
        )
    actions = np.asarray(data["actions"], dtype=np.float32)
    n_steps = len(actions)
    if n_steps == 0:
        raise ValueError("The offline dataset is empty (0 transitions)")
    rewards = np.asarray(data["rewards"], dtype=np.float64).reshape(-1)
    terminations = np.asarray(data["terminations"]).astype(bool).reshape(-1)
    truncations = np.asarray(data["truncations"]).astype(bool).reshape(-1)
    for name, value in (("rewards", rewards), ("terminations", terminations), ("truncations", truncations)):
        if len(value) != n_steps:
            raise ValueError(f"The dataset has {n_steps} actions but {len(value)} {name}")
    observations = data["observations"]
    if isinstance(observations, dict):
        observations = {key: np.asarray(value) for key, value in observations.items()}
    else:
        observations = np.asarray(observations)
    ends = terminations | truncations
    if "next_observations" in data and data["next_observations"] is not None:
        next_observations = data["next_observations"]
        next_observations = (
            {key: np.asarray(value) for key, value in next_observations.items()}
            if isinstance(next_observations, dict)
            else np.asarray(next_observations)
        )
        if _n_rows(observations) != n_steps or _n_rows(next_observations) != n_steps:
            raise ValueError(
                f"observations ({_n_rows(observations)}) and next_observations ({_n_rows(next_observations)}) must "
                f"have one row per transition ({n_steps})"
            )
    else:
        # Minari's layout: each episode's observations o_0..o_T, its T actions
        n_episodes = int(ends.sum()) + (0 if ends[-1] else 1)
        if _n_rows(observations) != n_steps + n_episodes:
            raise ValueError(
                f"Without next_observations, observations must hold N + number of episodes = {n_steps + n_episodes} "
                f"rows (each episode followed by its final observation, as Minari stores them), got "
                f"{_n_rows(observations)}. Pass next_observations explicitly otherwise."
            )
        episode_index = np.concatenate([[0], np.cumsum(ends)[:-1]])
        obs_index = np.arange(n_steps) + episode_index
        next_observations = _take(observations, obs_index + 1)
        observations = _take(observations, obs_index)
    if not ends[-1]:
        truncations = truncations.copy()
        truncations[-1] = True  # the data stops mid-episode: a time-limit end
    return dict(
        observations=observations,
        next_observations=next_observations,
        actions=actions,
        rewards=rewards,
        terminations=terminations,
        truncations=truncations,
        scaled=False,
        spaces=(None, None),
        n_dropped=0,
    )


def _concatenate(values: list[Any]) -> Obs:
    """Concatenate arrays (or dicts of arrays, key by key) along the time axis."""
    if isinstance(values[0], dict):
        return {key: np.concatenate([value[key] for value in values]) for key in values[0]}
    return np.concatenate(values)


def _from_minari(dataset: Any) -> dict[str, Any]:
    episodes = list(dataset.iterate_episodes())
    if not episodes or sum(len(episode.actions) for episode in episodes) == 0:
        raise ValueError(f"The Minari dataset {getattr(dataset, 'spec', dataset)} is empty (0 transitions)")

    arrays = _from_arrays(
        dict(
            observations=_concatenate([episode.observations for episode in episodes]),
            actions=np.concatenate([episode.actions for episode in episodes]),
            rewards=np.concatenate([episode.rewards for episode in episodes]),
            terminations=np.concatenate([episode.terminations for episode in episodes]),
            truncations=np.concatenate(
                [np.asarray(episode.truncations) | _episode_end(episode) for episode in episodes]
            ),
        )
    )
    arrays["spaces"] = (dataset.observation_space, dataset.action_space)
    return arrays


def _episode_end(episode: Any) -> np.ndarray:
    """Close every Minari episode at its last step (an episode cut without a flag ends there anyway)."""
    end = np.zeros(len(episode.actions), dtype=bool)
    if not (episode.terminations[-1] or episode.truncations[-1]):
        end[-1] = True
    return end


def _from_sb3_buffer(buffer: ReplayBuffer) -> dict[str, Any]:
    """Transitions of a saved SB3 replay buffer in time order per env (actions are already scaled)."""
    size = buffer.buffer_size if buffer.full else buffer.pos
    if size == 0:
        raise ValueError("The saved replay buffer is empty (0 transitions)")
    order = (np.arange(size) + buffer.pos) % buffer.buffer_size if buffer.full else np.arange(size)
    obs_store, next_store = buffer.observations, getattr(buffer, "next_observations", None)
    optimize = bool(getattr(buffer, "optimize_memory_usage", False))
    if optimize or next_store is None:
        raise ValueError(
            "Replay buffers saved with optimize_memory_usage=True are not supported offline (their final "
            "observations are not all stored); save one with optimize_memory_usage=False"
        )
    parts: dict[str, list[Any]] = {k: [] for k in ("observations", "next_observations", "actions", "rewards", "term", "trunc")}
    for env_idx in range(buffer.n_envs):
        parts["observations"].append(_take(obs_store, (order, env_idx)))
        parts["next_observations"].append(_take(next_store, (order, env_idx)))
        parts["actions"].append(buffer.actions[order, env_idx].reshape(size, -1))
        parts["rewards"].append(buffer.rewards[order, env_idx])
        dones = buffer.dones[order, env_idx].astype(bool)
        timeouts = buffer.timeouts[order, env_idx].astype(bool)
        trunc = dones & timeouts
        trunc[-1] = trunc[-1] or not dones[-1]  # an env's stream is cut here
        parts["term"].append(dones & ~timeouts)
        parts["trunc"].append(trunc)

    arrays = _from_arrays(
        dict(
            observations=_concatenate(parts["observations"]),
            next_observations=_concatenate(parts["next_observations"]),
            actions=np.concatenate(parts["actions"]),
            rewards=np.concatenate(parts["rewards"]),
            terminations=np.concatenate(parts["term"]),
            truncations=np.concatenate(parts["trunc"]),
        )
    )
    arrays["scaled"] = True
    arrays["spaces"] = (buffer.observation_space, buffer.action_space)
    return arrays


def read_dataset(dataset: Any) -> dict[str, Any]:
    """Any accepted dataset (see the module docstring) as checked arrays, one row per transition."""
    if isinstance(dataset, ReplayBuffer):
        return _from_sb3_buffer(dataset)
    if isinstance(dataset, dict):
        return _from_arrays(dataset)
    if hasattr(dataset, "iterate_episodes") and hasattr(dataset, "observation_space"):
        return _from_minari(dataset)
    if isinstance(dataset, str | pathlib.Path):
        path = pathlib.Path(dataset)
        if path.suffix == ".npz" and path.exists():
            with np.load(path, allow_pickle=False) as npz:
                return _from_arrays({key: npz[key] for key in npz.files})
        if path.suffix in (".pkl", ".pickle") or path.exists() or path.with_suffix(".pkl").exists():
            loaded = load_from_pkl(path)
            if not isinstance(loaded, ReplayBuffer):
                raise ValueError(f"{path} holds a {type(loaded).__name__}, not a replay buffer saved by save_replay_buffer")
            return _from_sb3_buffer(loaded)
        try:
            import minari
        except ImportError as error:  # pragma: no cover
            raise ImportError(f"{dataset!r} is no file; to load it as a Minari id: pip install 'sb3_epr[offline]'") from error
        local = minari.list_local_datasets()
        if str(dataset) not in local:
            raise ValueError(
                f"{dataset!r} is neither a file nor a local Minari dataset (local ones: {sorted(local)}); "
                "EPR never downloads datasets: use minari.download_dataset first"
            )
        return _from_minari(minari.load_dataset(str(dataset)))
    raise TypeError(
        f"Unsupported offline dataset {type(dataset).__name__}: pass a Minari dataset or local id, the path of a "
        f"saved replay buffer, or a dict / .npz path of {list(REQUIRED_KEYS)}"
    )


@dataclass(frozen=True)
class BufferSpec:
    """
    What a replay buffer must fit, and how the model builds one.

    :param observation_space: the model's observation space
    :param action_space: the model's action space
    :param history_length: L, the window length the buffer builds
    :param device: where the buffer's samples go
    :param buffer_class: the model's history buffer class
    :param buffer_kwargs: the model's ``replay_buffer_kwargs``
    :param scale_action: the policy's scaling of env actions to [-1, 1]
    :param n_envs: the number of envs of the model's env (None: no env)
    :param verbose: the model's verbosity
    """

    observation_space: spaces.Space
    action_space: spaces.Space
    history_length: int
    device: th.device
    buffer_class: type[HistoryReplayBuffer]
    buffer_kwargs: dict[str, Any] = field(default_factory=dict)
    scale_action: Callable[[np.ndarray], np.ndarray] = lambda action: action
    n_envs: int | None = None
    verbose: int = 0


def load_offline_buffer(dataset: Any, spec: BufferSpec) -> HistoryReplayBuffer:
    """
    Read, check and store a dataset in a fresh history buffer of the model's kind (nothing is trained here).

    :param dataset: see the module docstring
    :param spec: what the buffer must fit (the model's spaces, history length, device and buffer class)
    :return: the filled buffer
    """
    arrays = read_dataset(dataset)
    dataset_obs_space, dataset_action_space = arrays["spaces"]
    _check_space_match(dataset_obs_space, spec.observation_space, "observation")
    _check_space_match(dataset_action_space, spec.action_space, "action")
    _check_obs_space(arrays["observations"], spec.observation_space, "The dataset does not fit the model")
    _check_obs_space(arrays["next_observations"], spec.observation_space, "The dataset does not fit the model")
    action_space = spec.action_space
    assert isinstance(action_space, spaces.Box)
    actions = arrays["actions"]
    if actions.reshape(len(actions), -1).shape[1] != int(np.prod(action_space.shape)):
        raise ValueError(f"The dataset's actions have shape {actions.shape[1:]}, the model's action space is {action_space}")
    _check_finite("observations", arrays["observations"])
    _check_finite("next_observations", arrays["next_observations"])
    _check_finite("rewards", arrays["rewards"])
    _check_finite("actions", actions)
    if arrays["scaled"]:
        scaled = actions.reshape(len(actions), *action_space.shape)
    else:
        low, high = action_space.low, action_space.high
        shaped = actions.reshape(len(actions), *action_space.shape)
        outside = (shaped < low - 1e-6) | (shaped > high + 1e-6)
        if np.any(outside):
            first = int(np.argwhere(outside.reshape(len(actions), -1))[0, 0])
            raise ValueError(
                f"The dataset's actions leave the model's action space {action_space} (first at transition {first})"
            )
        scaled = spec.scale_action(actions.reshape(len(actions), *action_space.shape))

    n_steps = len(actions)
    kwargs = {k: v for k, v in spec.buffer_kwargs.items() if k not in ("history_length", "optimize_memory_usage")}
    buffer: HistoryReplayBuffer = spec.buffer_class(  # type: ignore[misc]
        max(n_steps, 2),
        spec.observation_space,
        action_space,
        device=spec.device,
        n_envs=1,
        optimize_memory_usage=False,
        history_length=spec.history_length,
        **kwargs,
    )
    buffer.start_new_episodes()
    buffer.add_transitions(
        arrays["observations"],
        arrays["next_observations"],
        scaled.reshape(n_steps, -1),
        arrays["rewards"].astype(np.float32),
        arrays["terminations"],
        arrays["truncations"],
    )
    if arrays["n_dropped"] and spec.verbose >= 1:
        print(f"Offline dataset: dropped {arrays['n_dropped']} transitions without a successor row (D4RL layout)")
    return buffer


def check_buffer_fits(buffer: Any, spec: BufferSpec, online: bool = False) -> None:
    """
    Raise a clear error if a replay buffer does not fit the model: another class than a history buffer, another
    history length L, other observation or action spaces, and (``online``: to collect into it) another number of
    envs. Used by ``learn_offline`` (an empty buffer is refused there) and ``load_replay_buffer``.

    :param buffer: the buffer
    :param spec: what the buffer must fit
    :param online: the buffer will also receive the model's env steps (``load_replay_buffer``)
    """
    where = "load_replay_buffer()" if online else "learn_offline()"
    if not isinstance(buffer, HistoryReplayBuffer):
        hint = (
            " It can be read as an offline dataset: model.learn_offline(path_of_the_pickle)."
            if isinstance(buffer, ReplayBuffer)
            else ""
        )
        raise TypeError(
            f"The replay buffer passed to {where} is a {type(buffer).__name__}; EPR needs a HistoryReplayBuffer "
            f"(saved by an EPR model).{hint}"
        )
    if buffer.history_length != spec.history_length:
        raise ValueError(
            f"The replay buffer builds windows of {buffer.history_length} steps, the model's history_length is "
            f"{spec.history_length}"
        )
    _check_space_match(buffer.observation_space, spec.observation_space, "observation")
    _check_space_match(buffer.action_space, spec.action_space, "action")
    if online and spec.n_envs is not None and buffer.n_envs != spec.n_envs:
        raise ValueError(
            f"The replay buffer was filled by {buffer.n_envs} envs, the model's env has {spec.n_envs}: it cannot "
            "store the model's steps (use it offline with learn_offline(), or an env with as many envs)"
        )
    if not online and buffer.stored_size() == 0:
        raise ValueError("The replay buffer passed to learn_offline() is empty (0 transitions)")


class OfflineSource:
    """
    The dataset that ``learn_offline`` loaded into the model's buffer (its path, or the object itself), so that a
    call with the same dataset continues on that buffer instead of reading it again.
    """

    def __init__(self) -> None:
        self.dataset: Any = None
        self.by_path = False

    def forget(self) -> None:
        """The buffer no longer holds only that dataset (``learn()`` collected into it, say)."""
        self.dataset, self.by_path = None, False

    def remember(self, dataset: Any) -> None:
        self.by_path = isinstance(dataset, str | pathlib.Path)
        self.dataset = dataset

    def holds(self, dataset: Any) -> bool:
        """Whether ``dataset`` is the one remembered (the same path, or the same object)."""
        if self.dataset is None:
            return False
        if not self.by_path:
            return dataset is self.dataset
        if not isinstance(dataset, str | pathlib.Path):
            return False
        return pathlib.Path(dataset).resolve() == pathlib.Path(self.dataset).resolve()


def offline_buffer(
    dataset: Any, current: HistoryReplayBuffer | None, source: OfflineSource, spec: BufferSpec, replace_buffer: bool
) -> HistoryReplayBuffer:
    """
    The buffer ``learn_offline`` trains on: the given buffer, the current one (same dataset as last time), or a
    new one read from the dataset. A current buffer that holds other transitions is only replaced with
    ``replace_buffer=True``.

    :param dataset: what ``learn_offline`` was given
    :param current: the model's replay buffer (None: none yet)
    :param source: what the current buffer was read from (updated here)
    :param spec: what the buffer must fit
    :param replace_buffer: allow replacing a current buffer that holds transitions
    """
    buffer: HistoryReplayBuffer | None = None
    if isinstance(dataset, HistoryReplayBuffer):
        check_buffer_fits(dataset, spec)
        buffer = dataset
    elif current is not None and source.holds(dataset):
        return current
    if current is not None and current is not buffer and current.stored_size() > 0 and not replace_buffer:
        raise ValueError(
            f"learn_offline() would replace the replay buffer, which holds {current.stored_size()} transitions "
            "(collected by learn(), loaded, or another dataset). Save it with save_replay_buffer() and pass "
            "replace_buffer=True, or pass model.replay_buffer to continue training on it."
        )
    if buffer is None:
        buffer = load_offline_buffer(dataset, spec)
        source.remember(dataset)
    return buffer


def ood_penalty_step(
    policy: EPRPolicy, data: HistoryReplayBufferSamples, bonus: EllipticalBonus, beta: float, critic_trains_encoder: bool
) -> th.Tensor:
    """
    The LCB where the critic is queried off the data (``learn_offline(..., ood_penalty=True)``): Q(x_t, a) is
    regressed toward ``min_j Q'_j(x_t, a) - beta b(x_t, a)`` for a ~ pi(x_t) and a ~ U(-1, 1), as PBRL's
    out-of-distribution target, updating the critic heads only.

    :param policy: the model's policy
    :param data: a batch of windows
    :param bonus: Sigma and its bonus b
    :param beta: beta >= 0
    :param critic_trains_encoder: the critic reads phi from the online f (else from the target f)
    :return: the loss (detached)
    """
    with th.no_grad():
        history = policy.history_features(data.observations, data.history_actions, data.history_mask)
        actions_pi, _ = policy.actor.action_log_prob(policy.actor_input(history))
        uniform = th.rand_like(actions_pi) * 2 - 1
        histories, actions = th.cat([history, history]), th.cat([actions_pi, uniform])
        phi_target = policy.phi(histories, actions, target=True)
        next_q = policy.critic_target(phi_target).min(dim=1, keepdim=True).values
        target_q = next_q - beta * bonus(phi_target).reshape(-1, 1)
        phi = policy.phi(histories, actions) if critic_trains_encoder else phi_target
    loss = soft_q_loss(policy.critic(phi), target_q)
    policy.critic_optimizer.zero_grad()
    loss.backward()
    policy.critic_optimizer.step()
    return loss.detach()
