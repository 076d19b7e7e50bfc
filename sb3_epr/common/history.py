"""
The rolling per-env history window used while acting (collecting rollouts and in ``predict``).

It holds, for each env, the window ``x_t = (o_{t-L+1}, a_{t-L+1}, ..., a_{t-1}, o_t)`` in the same layout as
:class:`sb3_epr.common.buffers.HistoryReplayBufferSamples`: observations ``(n_envs, L, *obs_shape)``, the
actions between them ``(n_envs, L - 1, action_dim)`` and a mask ``(n_envs, L)`` that is 0 before the episode start.
"""

from typing import NamedTuple

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape

ObsLike = np.ndarray | dict[str, np.ndarray]


class HistoryState(NamedTuple):
    """
    The ``state`` that :meth:`sb3_epr.EPR.predict` returns and takes back, in the style of RecurrentPPO.

    :param observations: the window's observations, ``(n_envs, L, *obs_shape)`` (a dict of such for Dict spaces)
    :param history_actions: the actions between them, ``(n_envs, L - 1, action_dim)``
    :param history_mask: 1.0 for the steps inside the episode, ``(n_envs, L)``
    :param last_actions: the (scaled) action chosen at the window's last observation, ``(n_envs, action_dim)``;
        it joins the window when the next observation arrives
    """

    observations: ObsLike
    history_actions: np.ndarray
    history_mask: np.ndarray
    last_actions: np.ndarray


class HistoryWindow:
    """
    Rolling windows of length L for ``n_envs`` environments.

    :param observation_space: the env's observation space (Box or Dict)
    :param action_space: the env's Box action space
    :param history_length: L
    :param n_envs: number of environments
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box, history_length: int, n_envs: int):
        if history_length < 1:
            raise ValueError(f"history_length must be >= 1, got {history_length}")
        self.observation_space = observation_space
        self.history_length = history_length
        self.n_envs = n_envs
        self.is_dict = isinstance(observation_space, spaces.Dict)
        shapes = get_obs_shape(observation_space)
        if self.is_dict:
            assert isinstance(shapes, dict) and isinstance(observation_space, spaces.Dict)
            self.observations: ObsLike = {
                key: np.zeros((n_envs, history_length, *shapes[key]), dtype=observation_space[key].dtype)
                for key in shapes
            }
        else:
            assert isinstance(shapes, tuple)
            self.observations = np.zeros((n_envs, history_length, *shapes), dtype=observation_space.dtype)
        action_dim = get_action_dim(action_space)
        self.history_actions = np.zeros((n_envs, history_length - 1, action_dim), dtype=np.float32)
        self.history_mask = np.zeros((n_envs, history_length), dtype=np.float32)

    def _obs_items(self) -> list[tuple[str | None, np.ndarray]]:
        if isinstance(self.observations, dict):
            return list(self.observations.items())
        return [(None, self.observations)]

    def _pick(self, obs: ObsLike, key: str | None, window: np.ndarray) -> np.ndarray:
        """The observations of all envs for one key, shaped like a step of ``window``: ``(n_envs, *obs_shape)``
        (a Discrete observation arrives as ``(n_envs,)`` and is stored as ``(n_envs, 1)``)."""
        value = np.asarray(obs[key] if key is not None else obs)  # type: ignore[index]
        return value.reshape((self.n_envs, *window.shape[2:]))

    def reset(self, first_obs: ObsLike, env_mask: np.ndarray | None = None) -> None:
        """
        Start a new episode in the envs selected by ``env_mask`` (all if None) from their first observation.

        :param first_obs: observations of all envs, ``(n_envs, *obs_shape)``
        :param env_mask: boolean ``(n_envs,)``
        """
        envs = np.ones(self.n_envs, dtype=bool) if env_mask is None else np.asarray(env_mask, dtype=bool)
        for key, window in self._obs_items():
            window[envs] = 0
            window[envs, -1] = self._pick(first_obs, key, window)[envs]
        self.history_actions[envs] = 0.0
        self.history_mask[envs] = 0.0
        self.history_mask[envs, -1] = 1.0

    def push(self, actions: np.ndarray, new_obs: ObsLike, episode_starts: np.ndarray | None = None) -> None:
        """
        Append the executed (scaled) action and the next observation; restart the envs whose episode just began.

        :param actions: the actions taken at the window's last observation, ``(n_envs, action_dim)``
        :param new_obs: the next observations (the first of a new episode where ``episode_starts``)
        :param episode_starts: boolean ``(n_envs,)``
        """
        for key, window in self._obs_items():
            window[:, :-1] = window[:, 1:]
            window[:, -1] = self._pick(new_obs, key, window)
        if self.history_length > 1:
            self.history_actions[:, :-1] = self.history_actions[:, 1:]
            self.history_actions[:, -1] = np.asarray(actions).reshape(self.n_envs, -1)
        self.history_mask[:, :-1] = self.history_mask[:, 1:]
        self.history_mask[:, -1] = 1.0
        if episode_starts is not None and np.any(episode_starts):
            self.reset(new_obs, episode_starts)

    def to_state(self, last_actions: np.ndarray) -> HistoryState:
        """A copy of the windows as a :class:`HistoryState`, with the action just chosen."""
        obs: ObsLike
        if isinstance(self.observations, dict):
            obs = {key: value.copy() for key, value in self.observations.items()}
        else:
            obs = self.observations.copy()
        return HistoryState(obs, self.history_actions.copy(), self.history_mask.copy(), np.asarray(last_actions).copy())

    def load_state(self, state: HistoryState) -> None:
        """Replace the windows by those of ``state`` (checked by the caller)."""
        if isinstance(self.observations, dict):
            assert isinstance(state.observations, dict)
            self.observations = {key: np.array(value) for key, value in state.observations.items()}
        else:
            self.observations = np.array(state.observations)
        self.history_actions = np.array(state.history_actions, dtype=np.float32)
        self.history_mask = np.array(state.history_mask, dtype=np.float32)
