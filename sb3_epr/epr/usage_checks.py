"""
The checks EPR runs while it collects and acts: observations the env returns (:func:`check_observations`) and two
warnings shown once per model (:class:`OnceWarnings`): rewards of a huge magnitude, and ``predict`` called again
without the state while the window is longer than one step.
"""

import warnings
from typing import Any

import numpy as np

from sb3_epr.common.buffers import check_env_values


def check_observations(obs: np.ndarray | dict[str, np.ndarray], what: str, envs: np.ndarray | None = None) -> None:
    """
    Refuse NaN, inf and values beyond float32's range in observations of the env, as the buffer does.

    :param obs: the observations of all envs
    :param what: what they are, for the message
    :param envs: which envs to check (boolean, all if None)
    """
    items = obs.items() if isinstance(obs, dict) else [("obs", obs)]
    for key, value in items:
        value = np.asarray(value)
        if envs is not None and value.ndim > 0 and len(value) == len(envs):
            value = np.where(envs.reshape((-1,) + (1,) * (value.ndim - 1)), value, 0)
        check_env_values(f"{what} '{key}'", value)


class OnceWarnings:
    """
    The warnings a model shows once (per model, not saved).

    :param large_reward_threshold: rewards beyond this magnitude are warned about (the critic's loss grows as their
        square)
    """

    def __init__(self, large_reward_threshold: float = 1e6):
        self.large_reward_threshold = large_reward_threshold
        self.warned_large_rewards = False
        self.previous_predict_without_state = False
        self.warned_predict_without_state = False

    def check_rewards(self, reward: np.ndarray) -> None:
        """Warn once when a reward (as the critic sees it) exceeds ``large_reward_threshold``."""
        if self.warned_large_rewards or not np.size(reward):
            return
        largest = float(np.max(np.abs(np.asarray(reward, dtype=np.float64))))
        if largest > self.large_reward_threshold:
            self.warned_large_rewards = True
            warnings.warn(
                f"A reward of magnitude {largest:.3g} reached EPR (more than {self.large_reward_threshold:.0e}): the "
                "critic's TD loss grows as its square, and training is likely to be slow or unstable. Scale the "
                "rewards, e.g. with stable_baselines3.common.vec_env.VecNormalize(env, norm_reward=True) "
                "(this warning is shown once per model).",
                UserWarning,
                stacklevel=2,
            )

    def check_predict_state(self, state: Any, episode_start: np.ndarray | None, history_length: int) -> None:
        """Warn once when ``predict`` is called again without ``state`` while L > 1 (the window is lost)."""
        without_state = state is None and not (episode_start is not None and bool(np.all(episode_start)))
        if without_state and self.previous_predict_without_state and history_length > 1:
            if not self.warned_predict_without_state:
                self.warned_predict_without_state = True
                warnings.warn(
                    f"EPR.predict() was called again without a state, with history_length={history_length}: each "
                    "such call acts on a fresh window that holds only the current observation, so the history is "
                    "dropped. Pass the state returned by the previous call and episode_start, as evaluate_policy "
                    "does: `action, state = model.predict(obs, state=state, episode_start=episode_start)` "
                    "(this warning is shown once per model).",
                    UserWarning,
                    stacklevel=3,
                )
        self.previous_predict_without_state = without_state
