"""
Replay buffers that return history windows.

Each environment step is stored exactly once. The window
``x_t = (o_{t-L+1}, a_{t-L+1}, ..., a_{t-1}, o_t)`` of the paper is gathered at sample time with one
vectorised ``(batch, L)`` index array, so the memory of the buffer does not depend on ``history_length`` (L).

Steps that lie before the start of the episode of ``o_t`` (or that were already overwritten by the ring
buffer's write head) are zero-padded and flagged ``False`` in the window's mask.
"""

from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize

ObsArrays = dict[str, np.ndarray]
# Key under which a non-Dict observation is stored
_BOX_KEY = "obs"
# Episode step counters saturate here (only comparisons with k < L are needed)
_MAX_EPISODE_STEP = np.iinfo(np.uint16).max


class HistoryReplayBufferSamples(NamedTuple):
    """
    A batch of transitions ``(x_t, a_t, r_t, x_{t+1}, done_t)`` with history windows.

    :param observations: the observations of x_t, shape ``(B, L, *obs_shape)`` (a dict of such for Dict spaces)
    :param history_actions: the actions a_{t-L+1}, ..., a_{t-1} of x_t, shape ``(B, L - 1, action_dim)``
    :param history_mask: 1.0 where a step of x_t lies inside the episode, shape ``(B, L)``
    :param actions: the action a_t, shape ``(B, action_dim)``
    :param next_observations: the observations of x_{t+1}; its last step is o_{t+1}
    :param next_history_actions: the actions a_{t-L+2}, ..., a_t of x_{t+1}
    :param next_history_mask: the mask of x_{t+1}
    :param dones: 1.0 where the episode terminated at t (not where it was truncated), shape ``(B, 1)``
    :param rewards: r_t, shape ``(B, 1)``
    """

    observations: th.Tensor | TensorDict
    history_actions: th.Tensor
    history_mask: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor | TensorDict
    next_history_actions: th.Tensor
    next_history_mask: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_env_values(name: str, value: np.ndarray) -> None:
    """
    Raise a clear ``ValueError`` when values coming from an environment hold NaN or inf, or finite values beyond
    float32's range (the networks compute in float32, where they would become inf).

    :param name: what the values are (named in the message), e.g. ``"observation 'obs'"``
    :param value: the values of all envs, ``(n_envs, ...)``
    """
    value = np.asarray(value)
    if not np.issubdtype(value.dtype, np.floating):
        return
    if not np.all(np.isfinite(value)):
        bad_envs = np.unique(np.argwhere(~np.isfinite(value.reshape(len(value), -1)))[:, 0]).tolist()
        raise ValueError(
            f"The {name} from env index {bad_envs} contains NaN or inf. EPR refuses to store it, because it would "
            "turn the encoders and the critic into NaN. Find the source with "
            "stable_baselines3.common.vec_env.VecCheckNan, or clip/clean the values in a wrapper."
        )
    if value.dtype.itemsize > 4 and value.size and float(np.max(np.abs(value))) > _FLOAT32_MAX:
        too_big = np.abs(value.reshape(len(value), -1)) > _FLOAT32_MAX
        bad_envs = np.unique(np.argwhere(too_big)[:, 0]).tolist()
        raise ValueError(
            f"The {name} from env index {bad_envs} holds values beyond float32's range (|x| > {_FLOAT32_MAX:.3g}), "
            "which become inf in the networks and in the float32 buffers. Scale or clip them in a wrapper "
            "(e.g. gymnasium.wrappers.TransformObservation, or VecNormalize)."
        )


class HistoryReplayBuffer(ReplayBuffer):
    """
    Replay buffer storing every step once and building history windows of length L at sample time.

    It is a drop-in replacement of SB3's ``ReplayBuffer`` (it subclasses it, so ``save_replay_buffer`` and
    ``load_replay_buffer`` work), with the same constructor plus ``history_length``, and the same storage layout:
    ``observations`` (and ``next_observations``, unless ``optimize_memory_usage``) are arrays of shape
    ``(buffer_size, n_envs, *obs_shape)`` for Box, Discrete, ... spaces, and dicts of such for Dict spaces.

    :param buffer_size: Max number of elements in the buffer
    :param observation_space: Observation space
    :param action_space: Action space
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Do not store the next observation separately: o_{t+1} is read from the next
        slot, and the final observation of each episode is kept aside. Unlike SB3's ``ReplayBuffer``, this is
        exact, also together with ``handle_timeout_termination``.
    :param handle_timeout_termination: Handle timeout termination (due to timelimit) separately and treat the
        task as infinite horizon task (done is only set where the episode terminated).
    :param history_length: L, the number of observations in a window (L = 1 is the plain MDP case)
    """

    observations: np.ndarray | ObsArrays  # type: ignore[assignment]
    next_observations: np.ndarray | ObsArrays | None  # type: ignore[assignment]
    dones: np.ndarray
    timeouts: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        history_length: int = 1,
    ):
        if int(history_length) < 1:
            raise ValueError(f"history_length must be >= 1 (1 is the MDP case), got {history_length}")
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, int | np.integer) or buffer_size < 1:
            raise ValueError(f"buffer_size must be a positive integer, got {buffer_size!r}")
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"HistoryReplayBuffer needs a Box action space, got {action_space}")
        # Skip ReplayBuffer.__init__: it allocates per-step arrays of its own layout
        super(ReplayBuffer, self).__init__(buffer_size, observation_space, action_space, device, n_envs=n_envs)
        # As SB3: buffer_size // n_envs slots per env, at least 1 (2 when optimizing: o_{t+1} lives in the next slot)
        self.buffer_size = max(buffer_size // n_envs, 2 if optimize_memory_usage else 1)
        self.history_length = int(history_length)
        self.optimize_memory_usage = optimize_memory_usage
        self.handle_timeout_termination = handle_timeout_termination
        self.is_dict = isinstance(observation_space, spaces.Dict)

        self._obs_spaces: dict[str, spaces.Space] = (
            dict(observation_space.spaces) if isinstance(observation_space, spaces.Dict) else {_BOX_KEY: observation_space}
        )
        self._obs_shapes = {key: get_obs_shape(space) for key, space in self._obs_spaces.items()}

        def alloc(key: str) -> np.ndarray:
            dtype = self._obs_spaces[key].dtype
            return np.zeros((self.buffer_size, self.n_envs, *self._obs_shapes[key]), dtype=dtype)  # type: ignore[misc]

        observations = {key: alloc(key) for key in self._obs_spaces}
        next_observations = {} if optimize_memory_usage else {key: alloc(key) for key in self._obs_spaces}
        # SB3's layout: a dict for Dict spaces, an array otherwise (and no next observations when optimizing)
        if self.is_dict:
            self.observations, self.next_observations = observations, next_observations
        else:
            self.observations = observations[_BOX_KEY]
            self.next_observations = next_observations.get(_BOX_KEY)
        # Final observations of the episodes, kept aside when optimize_memory_usage=True: {(pos, env): obs}
        self._final_observations: dict[tuple[int, int], dict[str, np.ndarray]] = {}

        self.action_dim = get_action_dim(action_space)
        self.actions = np.zeros((self.buffer_size, self.n_envs, self.action_dim), dtype=np.float32)
        self.rewards = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        # Episode ends (terminated or truncated), and truncations among them
        self.dones = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        self.timeouts = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        # Index of each step inside its episode (0 at the first step), saturating
        self.episode_steps = np.zeros((self.buffer_size, self.n_envs), dtype=np.uint16)
        self._current_episode_step = np.zeros(self.n_envs, dtype=np.int64)

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickle; a buffer pickled when Box observations were stored as ``{"obs": array}`` gets SB3's layout."""
        if not state.get("is_dict", False):
            for name in ("observations", "next_observations"):
                if isinstance(state.get(name), dict):
                    state[name] = state[name].get(_BOX_KEY)
        self.__dict__.update(state)

    def _obs_store(self) -> ObsArrays:
        """The stored observations as a dict of arrays (views of ``observations``), the same for every space."""
        if isinstance(self.observations, dict):
            return self.observations
        return {_BOX_KEY: self.observations}

    def _next_obs_store(self) -> ObsArrays:
        """The stored next observations as a dict of arrays (empty when ``optimize_memory_usage``)."""
        if isinstance(self.next_observations, dict):
            return self.next_observations
        return {} if self.next_observations is None else {_BOX_KEY: self.next_observations}

    # ------------------------------------------------------------------ writing
    def _as_arrays(self, obs: np.ndarray | dict[str, np.ndarray]) -> ObsArrays:
        if self.is_dict:
            assert isinstance(obs, dict)
            return {key: np.asarray(obs[key]).reshape((self.n_envs, *self._obs_shapes[key])) for key in self._obs_spaces}
        return {_BOX_KEY: np.asarray(obs).reshape((self.n_envs, *self._obs_shapes[_BOX_KEY]))}

    def start_new_episodes(self) -> None:
        """Mark the next stored step of every env as the first of an episode (call it after ``env.reset()``)."""
        self._current_episode_step[:] = 0

    def truncate_episodes(self) -> None:
        """
        End the episode of every env at the last stored step, as a truncation (not a termination: its target still
        bootstraps from its next observation), and start new episodes with the next stored step. Call it before
        the envs are reset between two runs (``learn()`` does). With ``optimize_memory_usage`` the next observation
        of that step is kept aside first, as at the end of any episode, so the first step of the new episode does
        not overwrite it: the mode stays exact across runs, saves and resumes.
        """
        self.start_new_episodes()
        if not self.full and self.pos == 0:
            return
        last = (self.pos - 1) % self.buffer_size
        for env_idx in np.flatnonzero(~self.dones[last]):
            if self.optimize_memory_usage:
                slot = (last + 1) % self.buffer_size
                self._final_observations[(last, int(env_idx))] = {
                    key: array[slot, env_idx].copy() for key, array in self._obs_store().items()
                }
            self.dones[last, env_idx] = True
            self.timeouts[last, env_idx] = True

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray | dict[str, np.ndarray],
        next_obs: np.ndarray | dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        obs_arrays, next_arrays = self._as_arrays(obs), self._as_arrays(next_obs)
        reward = np.asarray(reward).reshape(self.n_envs)
        for key in obs_arrays:
            check_env_values(f"observation '{key}'", obs_arrays[key])
            check_env_values(f"next observation '{key}'", next_arrays[key])
        check_env_values("reward", reward)
        reward = reward.astype(np.float32)
        done = np.asarray(done, dtype=bool).reshape(self.n_envs)

        pos = self.pos
        observations, next_observations = self._obs_store(), self._next_obs_store()
        for key in obs_arrays:
            observations[key][pos] = obs_arrays[key]
            if self.optimize_memory_usage:
                # o_{t+1} goes in the next slot; it is overwritten by the next add (same value unless the episode ended)
                observations[key][(pos + 1) % self.buffer_size] = next_arrays[key]
            else:
                next_observations[key][pos] = next_arrays[key]
        if self.optimize_memory_usage:
            for env_idx in range(self.n_envs):
                self._final_observations.pop((pos, env_idx), None)
                if done[env_idx]:
                    self._final_observations[(pos, env_idx)] = {k: v[env_idx].copy() for k, v in next_arrays.items()}

        self.actions[pos] = np.asarray(action).reshape((self.n_envs, self.action_dim))
        self.rewards[pos] = reward
        self.dones[pos] = done
        if self.handle_timeout_termination:
            self.timeouts[pos] = [info.get("TimeLimit.truncated", False) for info in infos]
        else:
            self.timeouts[pos] = False  # (a cut by truncate_episodes() may have set it)
        self.episode_steps[pos] = np.minimum(self._current_episode_step, _MAX_EPISODE_STEP)
        self._current_episode_step = np.where(done, 0, self._current_episode_step + 1)

        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def add_transitions(
        self,
        observations: np.ndarray | dict[str, np.ndarray],
        next_observations: np.ndarray | dict[str, np.ndarray],
        actions: np.ndarray,
        rewards: np.ndarray,
        terminations: np.ndarray,
        truncations: np.ndarray,
    ) -> None:
        """
        Store N time-ordered transitions of a single env at once (vectorised; an offline dataset, say).

        The same as N calls of :meth:`add` with ``done = terminated or truncated`` and
        ``TimeLimit.truncated = truncated and not terminated``, in time order, continuing the current episode.

        :param observations: o_t, ``(N, *obs_shape)`` (a dict of such for Dict spaces)
        :param next_observations: o_{t+1}, same shape
        :param actions: a_t, scaled to [-1, 1], ``(N, action_dim)``
        :param rewards: r_t, ``(N,)``
        :param terminations: where the episode terminated at t, ``(N,)``
        :param truncations: where it was cut at t (time limit, end of the data), ``(N,)``
        """
        if self.n_envs != 1 or self.optimize_memory_usage:
            raise ValueError("add_transitions() needs a buffer with n_envs=1 and optimize_memory_usage=False")
        obs_arrays = self._as_batch_arrays(observations)
        next_arrays = self._as_batch_arrays(next_observations)
        actions = np.asarray(actions, dtype=np.float32).reshape(-1, self.action_dim)
        n_steps = len(actions)
        rewards = np.asarray(rewards, dtype=np.float32).reshape(n_steps)
        terminations = np.asarray(terminations, dtype=bool).reshape(n_steps)
        truncations = np.asarray(truncations, dtype=bool).reshape(n_steps)
        for key in obs_arrays:
            if len(obs_arrays[key]) != n_steps or len(next_arrays[key]) != n_steps:
                raise ValueError(f"observations '{key}' must have one row per action ({n_steps})")
            check_env_values(f"observation '{key}'", obs_arrays[key])
            check_env_values(f"next observation '{key}'", next_arrays[key])
        check_env_values("reward", rewards)
        dones = terminations | truncations
        # Index of each step inside its episode, the first episode continuing the current one
        index = np.arange(n_steps)
        starts_episode = np.concatenate([[False], dones[:-1]])
        episode_start = np.maximum.accumulate(np.where(starts_episode, index, 0))
        steps = index - episode_start
        first_end = int(np.argmax(starts_episode)) if starts_episode.any() else n_steps
        steps[:first_end] += int(self._current_episode_step[0])
        episode_steps = np.minimum(steps, _MAX_EPISODE_STEP)
        timeouts = truncations & ~terminations

        done_so_far = 0
        observations, next_observations = self._obs_store(), self._next_obs_store()
        while done_so_far < n_steps:  # contiguous chunks up to the end of the ring
            count = min(n_steps - done_so_far, self.buffer_size - self.pos)
            rows, slots = slice(done_so_far, done_so_far + count), slice(self.pos, self.pos + count)
            for key in obs_arrays:
                observations[key][slots, 0] = obs_arrays[key][rows]
                next_observations[key][slots, 0] = next_arrays[key][rows]
            self.actions[slots, 0] = actions[rows]
            self.rewards[slots, 0] = rewards[rows]
            self.dones[slots, 0] = dones[rows]
            if self.handle_timeout_termination:
                self.timeouts[slots, 0] = timeouts[rows]
            self.episode_steps[slots, 0] = episode_steps[rows]
            done_so_far += count
            self.pos += count
            if self.pos == self.buffer_size:
                self.full = True
                self.pos = 0
        self._current_episode_step[0] = 0 if dones[-1] else int(steps[-1]) + 1

    def _as_batch_arrays(self, obs: np.ndarray | dict[str, np.ndarray]) -> ObsArrays:
        if self.is_dict:
            if not isinstance(obs, dict):
                raise ValueError(f"Expected a dict of observations with keys {sorted(self._obs_spaces)}")
            return {key: np.asarray(obs[key]).reshape((-1, *self._obs_shapes[key])) for key in self._obs_spaces}
        return {_BOX_KEY: np.asarray(obs).reshape((-1, *self._obs_shapes[_BOX_KEY]))}

    # ------------------------------------------------------------------ reading
    def stored_size(self) -> int:
        """How many transitions may be sampled (all envs together)."""
        return len(self.valid_positions()) * self.n_envs

    def valid_positions(self) -> np.ndarray:
        """Positions that may be sampled as t."""
        if not self.full:
            return np.arange(self.pos)
        if self.optimize_memory_usage:
            # The slot at the write head holds o_{t+1} of the newest step, not its own observation
            return (np.arange(1, self.buffer_size) + self.pos) % self.buffer_size
        return np.arange(self.buffer_size)

    def _sample_positions(self, batch_size: int) -> np.ndarray:
        upper = self.buffer_size if self.full else self.pos
        if upper == 0:
            raise RuntimeError("Cannot sample from an empty replay buffer")
        if self.full and self.optimize_memory_usage:
            return (np.random.randint(1, self.buffer_size, size=batch_size) + self.pos) % self.buffer_size
        return np.random.randint(0, upper, size=batch_size)

    def _window_indices(self, batch_inds: np.ndarray, env_inds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Positions of the window of each sampled t and the mask of the steps inside its episode.

        :return: positions ``(B, L)`` from oldest to newest, and a boolean mask ``(B, L)``
        """
        offsets = np.arange(self.history_length - 1, -1, -1)  # k = L-1, ..., 0
        positions = (batch_inds[:, None] - offsets[None, :]) % self.buffer_size
        max_back = self.episode_steps[batch_inds, env_inds].astype(np.int64)
        # Never look past the oldest step still in the buffer (the write head)
        if self.full:
            first_valid = 1 if self.optimize_memory_usage else 0
            age = (batch_inds - self.pos) % self.buffer_size - first_valid
        else:
            age = batch_inds
        max_back = np.minimum(max_back, age)
        mask = offsets[None, :] <= max_back[:, None]
        return positions, mask

    def _gather_obs(
        self, positions: np.ndarray, env_inds: np.ndarray, mask: np.ndarray, env: VecNormalize | None
    ) -> ObsArrays:
        gathered = {key: array[positions, env_inds[:, None]] for key, array in self._obs_store().items()}
        # All the keys at once: VecNormalize.normalize_obs of a Dict space reads every key it normalizes
        out = self._normalize_obs_arrays(gathered, env)
        for values in out.values():
            values[~mask] = 0
        return out

    def _next_obs(self, batch_inds: np.ndarray, env_inds: np.ndarray) -> ObsArrays:
        if not self.optimize_memory_usage:
            return {key: array[batch_inds, env_inds] for key, array in self._next_obs_store().items()}
        next_inds = (batch_inds + 1) % self.buffer_size
        out = {key: array[next_inds, env_inds].copy() for key, array in self._obs_store().items()}
        for row in np.flatnonzero(self.dones[batch_inds, env_inds]):
            final = self._final_observations[(int(batch_inds[row]), int(env_inds[row]))]
            for key in out:
                out[key][row] = final[key]
        return out

    def _normalize_obs_arrays(self, obs: ObsArrays, env: VecNormalize | None) -> ObsArrays:
        if env is None:
            return {key: value.copy() for key, value in obs.items()}
        if self.is_dict:
            return env.normalize_obs(obs)  # type: ignore[return-value]
        return {_BOX_KEY: env.normalize_obs(obs[_BOX_KEY])}  # type: ignore[dict-item]

    def _to_obs_tensor(self, obs: ObsArrays) -> th.Tensor | TensorDict:
        tensors = {key: self.to_torch(value) for key, value in obs.items()}
        return tensors if self.is_dict else tensors[_BOX_KEY]

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> HistoryReplayBufferSamples:  # type: ignore[override]
        """
        Sample a batch of windows.

        :param batch_size: Number of transitions to sample
        :param env: associated VecNormalize, to normalize the observations and rewards
        """
        batch_inds = self._sample_positions(batch_size)
        return self._get_samples(batch_inds, env=env)

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None, env_indices: np.ndarray | None = None
    ) -> HistoryReplayBufferSamples:
        env_inds = np.random.randint(0, self.n_envs, size=len(batch_inds)) if env_indices is None else env_indices
        positions, mask = self._window_indices(batch_inds, env_inds)
        window = self._gather_obs(positions, env_inds, mask, env)
        actions = self.actions[positions, env_inds[:, None]]  # (B, L, A): a_{t-L+1}, ..., a_t
        actions[~mask] = 0.0

        next_obs = self._normalize_obs_arrays(
            {key: value[:, None] for key, value in self._next_obs(batch_inds, env_inds).items()}, env
        )
        next_window = {key: np.concatenate([window[key][:, 1:], next_obs[key]], axis=1) for key in window}
        next_mask = np.concatenate([mask[:, 1:], np.ones((len(batch_inds), 1), dtype=bool)], axis=1)

        terminated = self.dones[batch_inds, env_inds] & ~self.timeouts[batch_inds, env_inds]
        rewards = self._normalize_reward(self.rewards[batch_inds, env_inds].reshape(-1, 1), env)
        return HistoryReplayBufferSamples(
            observations=self._to_obs_tensor(window),
            history_actions=self.to_torch(actions[:, :-1]),
            history_mask=self.to_torch(mask.astype(np.float32)),
            actions=self.to_torch(actions[:, -1]),
            next_observations=self._to_obs_tensor(next_window),
            next_history_actions=self.to_torch(actions[:, 1:]),
            next_history_mask=self.to_torch(next_mask.astype(np.float32)),
            dones=self.to_torch(terminated.astype(np.float32).reshape(-1, 1)),
            rewards=self.to_torch(rewards.astype(np.float32)),
        )

    def samples_at(
        self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> HistoryReplayBufferSamples:
        """
        The windows of the transitions at given positions and envs (a batch of :meth:`sample` with chosen indices).

        :param batch_inds: positions t, among :meth:`valid_positions`
        :param env_indices: the env of each
        :param env: associated VecNormalize
        """
        return self._get_samples(np.asarray(batch_inds), env=env, env_indices=np.asarray(env_indices))

    def stored_transitions(
        self, max_samples: int, chunk_size: int = 4096, env: VecNormalize | None = None
    ) -> tuple[Iterator[HistoryReplayBufferSamples], float]:
        """
        Every stored transition (when there are at most ``max_samples``), or ``max_samples`` of them drawn
        uniformly with replacement, in chunks; and the weight N / M that makes the drawn ones stand for all N.

        :param max_samples: M
        :param chunk_size: transitions per chunk
        :param env: associated VecNormalize
        :return: an iterator of chunks, and the weight of each transition (1.0 when all are returned)
        """
        positions = self.valid_positions()
        n_stored = len(positions) * self.n_envs
        if n_stored == 0:
            raise RuntimeError("The replay buffer is empty: it holds no transition yet")
        if n_stored <= max_samples:
            batch_inds = np.repeat(positions, self.n_envs)
            env_inds = np.tile(np.arange(self.n_envs), len(positions))
            weight = 1.0
        else:
            batch_inds = positions[np.random.randint(0, len(positions), size=max_samples)]
            env_inds = np.random.randint(0, self.n_envs, size=max_samples)
            weight = n_stored / max_samples

        def chunks() -> Iterator[HistoryReplayBufferSamples]:
            for start in range(0, len(batch_inds), chunk_size):
                stop = start + chunk_size
                yield self._get_samples(batch_inds[start:stop], env=env, env_indices=env_inds[start:stop])

        return chunks(), weight

    def sample_observations(self, n_observations: int, env: VecNormalize | None = None) -> th.Tensor | TensorDict:
        """
        Sample single observations uniformly from the buffer (extra negatives o_i ~ p(o) of eq. 18).

        :param n_observations: number of observations
        :param env: associated VecNormalize
        """
        batch_inds = self._sample_positions(n_observations)
        env_inds = np.random.randint(0, self.n_envs, size=n_observations)
        obs = {key: array[batch_inds, env_inds] for key, array in self._obs_store().items()}
        return self._to_obs_tensor(self._normalize_obs_arrays(obs, env))


class DictHistoryReplayBuffer(HistoryReplayBuffer):
    """
    :class:`HistoryReplayBuffer` for Dict observation spaces: each key is stored once per step (images as uint8),
    and windows are returned as dicts of ``(B, L, *shape)`` tensors.

    Same parameters as :class:`HistoryReplayBuffer`.
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Space, *args: Any, **kwargs: Any):
        if not isinstance(observation_space, spaces.Dict):
            raise TypeError(f"DictHistoryReplayBuffer needs a Dict observation space, got {observation_space}")
        super().__init__(buffer_size, observation_space, *args, **kwargs)
