"""
EPR: Energy-based Predictive Representations, as an SB3 off-policy algorithm.

One gradient step of :meth:`EPR.train` (Algorithm 1, steps 4-7), in the order the code runs it:

1. representation: f~ = f(x_t, a_t)/||f||, g(o_{t+1}) and the negatives g(o_i) -> eq. 18
   (:func:`sb3_epr.epr.policies.representation_loss`);
2. entropy coefficient, as SAC;
3. critic: phi = phi(f~(x_t, a_t)) (eq. 9) from the online f ("joint", ``critic_trains_encoder=True``) or from the
   target copy of f with gradients stopped; TD target
   ``y = r + beta * b(x_t, a_t) + gamma (1 - done) (min_j Q'_j(phi'(x_{t+1}, a')) - alpha_ent log pi(a' | x_{t+1}))``
   with a' ~ pi(. | x_{t+1}), phi' from the target f and Q' the target heads; b is the elliptical bonus when a
   bonus is attached (beta = 0 otherwise). That is the UCB of ``learn()``. The LCB of ``learn_offline()`` plans
   with the pessimistic Q^ = Q - beta b(x, a) at *every* action (PEVI's form of "r - beta b", Jin et al. 2021):
   ``y = r + gamma (1 - done) (min_j Q'_j(phi') - beta b(x_{t+1}, a') - alpha_ent log pi(a' | x_{t+1}))``;
4. actor: ``alpha_ent log pi(a | x_t) - min_j Q_j(x_t, a)``, a ~ pi(. | x_t) (Algorithm 1, step 7); under the LCB
   ``- min_j Q_j(x_t, a) + beta b(x_t, a)``, so the actor is pushed away from actions the data do not cover;
5. Polyak updates of the critic heads (``tau``) and of f (``model_tau``).
"""

import io
import json
import os
import pathlib
import stat
import uuid
import warnings
import zipfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.sac.policies import Actor
from stable_baselines3.common.utils import FloatSchedule, polyak_update, update_learning_rate
from torch import nn
from torch.nn import functional as F

from sb3_epr.common.bonus import OptimismBonusCallback, check_bonus_arguments, find_bonus_callback
from sb3_epr.common.buffers import DictHistoryReplayBuffer, HistoryReplayBuffer
from sb3_epr.common.history import HistoryState, HistoryWindow
from sb3_epr.epr.policies import (
    CnnPolicy,
    EPRPolicy,
    MlpPolicy,
    MultiInputPolicy,
    RandomFeatureCritic,
    representation_loss,
)

SelfEPR = TypeVar("SelfEPR", bound="EPR")


@contextmanager
def _frozen(*modules: nn.Module) -> Iterator[None]:
    """Stop parameter gradients of ``modules`` (inputs still get gradients), e.g. for the actor loss."""
    params = [p for module in modules for p in module.parameters() if p.requires_grad]
    for param in params:
        param.requires_grad_(False)
    try:
        yield
    finally:
        for param in params:
            param.requires_grad_(True)


def _atomic_write(
    path: str | pathlib.Path | io.BufferedIOBase, suffix: str, write: Callable[[pathlib.Path | io.BufferedIOBase], None]
) -> None:
    """
    Run ``write`` on a temporary file next to ``path`` (SB3's naming: ``.<suffix>`` added when the path has none),
    flush it to disk, then ``os.replace`` it onto the final path. On any error the temporary file is removed and the
    file at ``path``, if any, is left as it was. Streams are written directly.
    """
    if not isinstance(path, str | pathlib.Path):
        write(path)
        return
    final = pathlib.Path(path)
    if final.suffix == "":
        final = final.with_name(f"{final.name}.{suffix}")
    if final.is_dir():
        raise IsADirectoryError(f"Cannot save to {final}: it is a folder")
    final.parent.mkdir(parents=True, exist_ok=True)
    temporary = final.with_name(f".{final.name}.{uuid.uuid4().hex}.tmp")
    try:
        write(temporary)
        with open(temporary, "rb+") as written:
            os.fsync(written.fileno())
        if final.exists():
            os.chmod(temporary, stat.S_IMODE(final.stat().st_mode))
        os.replace(temporary, final)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def _policy_module(data: dict[str, Any]) -> str:
    policy_class = data.get("policy_class")
    return policy_class.get("__module__", "?") if isinstance(policy_class, dict) else "?"


def _check_epr_file(path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Raise a clear error if ``path`` is not a model saved by EPR (before SB3 tries to rebuild it)."""
    what = path if isinstance(path, str | pathlib.Path) else "the given stream"
    try:
        if isinstance(path, str | pathlib.Path):
            candidate = pathlib.Path(path)
            if not candidate.exists() and candidate.with_suffix(".zip").exists():
                candidate = candidate.with_suffix(".zip")
            if not candidate.exists():
                raise FileNotFoundError(f"No EPR model at {path} (nor {path}.zip)")
            with zipfile.ZipFile(candidate) as archive:
                data = json.loads(archive.read("data"))
        else:
            start = path.tell()
            with zipfile.ZipFile(path) as archive:  # type: ignore[arg-type]
                data = json.loads(archive.read("data"))
            path.seek(start)
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{what} is not a model saved by EPR.save() (not an SB3 zip archive: {error})") from error
    policy_class = json.dumps(data.get("policy_class", ""))
    if "history_length" not in data or "sb3_epr" not in policy_class:
        raise ValueError(
            f"{what} is an SB3 archive but not an EPR model (its policy comes from {_policy_module(data)!r}"
            " and it has no history_length). Load it with the algorithm class that saved it."
        )


class EPR(OffPolicyAlgorithm):
    """
    Energy-based Predictive Representations (EPR) with a soft actor-critic on random features.

    It takes every argument of SB3's SAC, plus EPR's own (marked with the paper's symbol).

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, MultiInputPolicy, or an EPRPolicy subclass)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate of the actor, the critic heads and the entropy coefficient
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the uniformly random warm-up policy pi_0 (Algorithm 1) to collect
        before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the Polyak coefficient of the target critic heads
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps, or a tuple of frequency and unit like
        ``(5, "step")`` or ``(2, "episode")``
    :param gradient_steps: How many gradient steps to do after each rollout (-1: as many as env steps collected)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: a :class:`HistoryReplayBuffer` subclass (None selects it, or its Dict variant)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation
    :param optimize_memory_usage: Store each observation once (exact, also at timeouts)
    :param ent_coef: Entropy regularization coefficient ('auto' or 'auto_0.1' to learn it, starting at 0.1)
    :param target_update_interval: update the target critic heads every ``target_update_interval`` gradient steps
    :param target_entropy: target entropy when learning ``ent_coef`` ('auto': -dim(A))
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling during the warm up phase
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation (e.g. ``net_arch``)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators (it also fixes the random directions omega)
    :param device: Device (cpu, cuda, ...) on which the code should be run
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    :param history_length: L, the number of observations in the window x_t (1: the MDP case)
    :param embedding_dim: d, the size of f(x, a) and g(o)
    :param n_random_features: n, the number of random directions omega_i ~ N(0, I_d) of eq. 9
    :param energy_lambda: lambda of the energy f^T (g + lambda f) (eq. 6, 18)
    :param normalization_coef: alpha, the weight of the normalisation term of eq. 18
    :param model_learning_rate: learning rate of f and g (the paper's "model lr")
    :param model_tau: Polyak coefficient of the target copy of f that the TD target (and, when
        ``critic_trains_encoder=False``, the critic) reads
    :param n_extra_negatives: number of extra negatives o_i ~ p(o) sampled from the buffer for eq. 18, on top of
        the batch's own next observations
    :param representation_updates: updates of (f, g) on eq. 18 per critic update
    :param random_action_prob: 1 - xi of Algorithm 1's mixture xi pi + (1 - xi) pi_0 after the warm-up:
        the probability that an env takes a uniformly random action
    :param critic_trains_encoder: whether the critic's TD loss also trains f (the default, chosen by the learning
        benchmark; CTRL-SAC and SPEDE stop that gradient and read phi from the target f)
    :param bonus_coef: beta >= 0 of the elliptical bonus b = sqrt(phi^T Sigma^-1 phi) (eq. 19): learn() adds
        beta * b to the reward (UCB), learn_offline() subtracts it (LCB); 0 (default): no bonus, no Sigma. When
        non-zero, an :class:`~sb3_epr.common.bonus.OptimismBonusCallback` is attached automatically
    :param bonus_ridge: lambda_b > 0 of Sigma = lambda_b I + sum_i phi_i phi_i^T
    :param bonus_refresh_interval: K, gradient updates between two refreshes of Sigma and its Cholesky factor
        (after a warm-up of refreshes at 1, 2, 4, ... updates, while f moves fastest)
    :param bonus_sigma_mode: how Sigma follows the drifting phi: ``"rebuild"`` (default: from scratch every K updates
        with the current target f over the buffer, eq. 19 as written and count-based) or ``"decay"`` (decayed
        accumulation of the replayed batches); see :class:`~sb3_epr.common.bonus.OptimismBonusCallback`
    :param bonus_decay: the decay of Sigma per update in ``"decay"`` mode
    :param bonus_rebuild_samples: M, the most buffer transitions a rebuild reads (weighted N / M when N > M)
    :param bonus_schedule: beta's schedule: ``"constant"`` or ``"linear"`` (down to 0 at the end of the run)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: EPRPolicy
    replay_buffer: HistoryReplayBuffer
    actor: Actor
    critic: RandomFeatureCritic
    critic_target: RandomFeatureCritic

    def __init__(
        self,
        policy: str | type[EPRPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        history_length: int = 1,
        embedding_dim: int = 64,
        n_random_features: int = 256,
        energy_lambda: float = 0.0,
        normalization_coef: float = 1.0,
        model_learning_rate: float | Schedule = 3e-4,
        model_tau: float = 0.005,
        n_extra_negatives: int = 0,
        representation_updates: int = 1,
        random_action_prob: float = 0.0,
        critic_trains_encoder: bool = True,
        bonus_coef: float = 0.0,
        bonus_ridge: float = 1.0,
        bonus_refresh_interval: int = 1000,
        bonus_sigma_mode: str = "rebuild",
        bonus_decay: float = 0.999,
        bonus_rebuild_samples: int = 10_000,
        bonus_schedule: str = "constant",
    ):
        check_bonus_arguments(
            bonus_ridge, bonus_coef, bonus_refresh_interval, bonus_sigma_mode, bonus_decay, bonus_rebuild_samples,
            bonus_schedule,
        )
        self._check_arguments(
            history_length=history_length,
            embedding_dim=embedding_dim,
            n_random_features=n_random_features,
            buffer_size=buffer_size,
            batch_size=batch_size,
            representation_updates=representation_updates,
            n_extra_negatives=n_extra_negatives,
            normalization_coef=normalization_coef,
            model_tau=model_tau,
            tau=tau,
            random_action_prob=random_action_prob,
            target_update_interval=target_update_interval,
        )
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            supported_action_spaces=None,  # checked below, with a clearer message
            support_multi_env=True,
        )
        self._check_action_space()
        self.target_entropy = target_entropy
        self.log_ent_coef: th.Tensor | None = None
        self.ent_coef = ent_coef
        self.target_update_interval = target_update_interval
        self.ent_coef_optimizer: th.optim.Adam | None = None
        self.history_length = int(history_length)
        self.embedding_dim = int(embedding_dim)
        self.n_random_features = int(n_random_features)
        self.energy_lambda = float(energy_lambda)
        self.normalization_coef = float(normalization_coef)
        self.model_learning_rate = model_learning_rate
        self.model_tau = float(model_tau)
        self.n_extra_negatives = int(n_extra_negatives)
        self.representation_updates = int(representation_updates)
        self.random_action_prob = float(random_action_prob)
        self.critic_trains_encoder = bool(critic_trains_encoder)
        # The rolling per-env window used while collecting (rebuilt at each learn(), not saved)
        self._rollout_window: HistoryWindow | None = None
        # Reward bonus b(x, a) and its coefficient beta, set by OptimismBonusCallback (None: no bonus)
        self.reward_bonus: Callable[[th.Tensor], th.Tensor] | None = None
        # Under the LCB (offline), the differentiable b(x, a) subtracted from Q at the target's and the actor's actions
        self.value_penalty: Callable[[th.Tensor], th.Tensor] | None = None
        self.bonus_coef_value = 0.0
        self.bonus_coef = float(bonus_coef)
        self.bonus_ridge = float(bonus_ridge)
        self.bonus_refresh_interval = int(bonus_refresh_interval)
        self.bonus_sigma_mode = bonus_sigma_mode
        self.bonus_decay = float(bonus_decay)
        self.bonus_rebuild_samples = int(bonus_rebuild_samples)
        self.bonus_schedule = bonus_schedule
        self._offline = False  # True while learn_offline() runs: the bonus is subtracted

        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ checks
    @staticmethod
    def _check_arguments(**values: Any) -> None:
        positive_ints = ("history_length", "embedding_dim", "n_random_features", "buffer_size", "batch_size")
        for name in positive_ints:
            value = values[name]
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                extra = " (1 is the MDP case)" if name == "history_length" else ""
                raise ValueError(f"{name} must be a positive integer{extra}, got {value!r}")
        if int(values["representation_updates"]) < 1:
            raise ValueError(f"representation_updates must be >= 1, got {values['representation_updates']!r}")
        if int(values["n_extra_negatives"]) < 0:
            raise ValueError(f"n_extra_negatives must be >= 0, got {values['n_extra_negatives']!r}")
        if int(values["target_update_interval"]) < 1:
            raise ValueError(f"target_update_interval must be >= 1, got {values['target_update_interval']!r}")
        if values["normalization_coef"] < 0:
            raise ValueError(f"normalization_coef (alpha) must be >= 0, got {values['normalization_coef']!r}")
        for name in ("tau", "model_tau"):
            if not 0.0 < values[name] <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {values[name]!r}")
        if not 0.0 <= values["random_action_prob"] <= 1.0:
            raise ValueError(f"random_action_prob must be in [0, 1], got {values['random_action_prob']!r}")

    def _check_action_space(self) -> None:
        action_space = getattr(self, "action_space", None)
        if action_space is not None and not isinstance(action_space, spaces.Box):
            raise TypeError(
                f"EPR is for continuous control and needs a gymnasium.spaces.Box action space, got {action_space}"
            )

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        self._check_action_space()
        if self.replay_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            self.replay_buffer_class = DictHistoryReplayBuffer if is_dict else HistoryReplayBuffer
        if not issubclass(self.replay_buffer_class, HistoryReplayBuffer):
            raise TypeError(
                f"EPR needs a HistoryReplayBuffer (it samples history windows), got {self.replay_buffer_class.__name__}"
            )
        self.replay_buffer_kwargs = {**self.replay_buffer_kwargs, "history_length": self.history_length}
        if "optimizer_kwargs" not in self.policy_kwargs and self.device.type in ("cpu", "cuda"):
            # Fused Adam: one kernel per step instead of a loop over the parameters (faster updates, most at the
            # paper's sizes); pass optimizer_kwargs={} in policy_kwargs to opt out
            self.policy_kwargs = {**self.policy_kwargs, "optimizer_kwargs": {"fused": True}}
        self.policy_kwargs = {
            **self.policy_kwargs,
            "history_length": self.history_length,
            "embedding_dim": self.embedding_dim,
            "n_random_features": self.n_random_features,
            "energy_lambda": self.energy_lambda,
            "critic_trains_encoder": self.critic_trains_encoder,
            "model_learning_rate": self.model_learning_rate,
        }
        super()._setup_model()
        self._create_aliases()
        self.model_lr_schedule = FloatSchedule(self.model_learning_rate)
        if self.target_entropy == "auto":
            self.target_entropy = float(-np.prod(self.action_space.shape).astype(np.float32))  # type: ignore[union-attr,arg-type]
        else:
            self.target_entropy = float(self.target_entropy)

        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            init_value = 1.0
            if "_" in self.ent_coef:
                init_value = float(self.ent_coef.split("_")[1])
                if init_value <= 0.0:
                    raise ValueError(f"The initial value of ent_coef must be > 0, got {self.ent_coef}")
            self.log_ent_coef = th.log(th.ones(1, device=self.device) * init_value).requires_grad_(True)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1))
        else:
            self.ent_coef_tensor = th.tensor(float(self.ent_coef), device=self.device)

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        env_resets = reset_num_timesteps or self._last_obs is None
        total_timesteps, callback = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if env_resets or self._rollout_window is None:
            # A new episode starts in every env: the buffer must not join it to the previous step
            self.replay_buffer.start_new_episodes()
            assert self.env is not None
            self._rollout_window = HistoryWindow(
                self.observation_space, self.action_space, self.history_length, self.env.num_envs  # type: ignore[arg-type]
            )
            self._rollout_window.reset(self._last_obs)  # type: ignore[arg-type]
        return total_timesteps, callback

    # ------------------------------------------------------------------ acting
    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Act from the rolling window; pi_0 (uniform) during the warm-up and with ``random_action_prob``."""
        assert isinstance(self.action_space, spaces.Box)
        if self.num_timesteps < learning_starts and not (self.use_sde and self.use_sde_at_warmup):
            scaled_action = self.policy.scale_action(np.array([self.action_space.sample() for _ in range(n_envs)]))
        else:
            assert self._rollout_window is not None
            self.policy.set_training_mode(False)
            scaled_action = self.policy.scaled_actions(self._rollout_window, deterministic=False)
            if self.random_action_prob > 0:
                uniform = np.random.rand(n_envs) < self.random_action_prob
                if np.any(uniform):
                    random_actions = np.array([self.action_space.sample() for _ in range(n_envs)])
                    scaled_action[uniform] = self.policy.scale_action(random_actions)[uniform]
        if action_noise is not None:
            scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled_action), scaled_action

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        assert self._rollout_window is not None
        # The window moves on with the executed action; it restarts where an episode ended (new_obs is then
        # the first observation of the next episode, VecEnv resets automatically)
        self._rollout_window.push(buffer_action, new_obs, dones)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, HistoryState]:
        """
        Get the action from the history window (see :meth:`EPRPolicy.predict`).

        :param observation: the input observation
        :param state: the window returned by the previous call (None: a fresh window)
        :param episode_start: where the window must restart (evaluate_policy passes it)
        :param deterministic: Whether or not to return deterministic actions.
        :return: the model's action and the next state (the window)
        """
        self._warn_if_history_dropped(state, episode_start)
        return self.policy.predict(observation, state, episode_start, deterministic)

    # predict() called without a state by the previous call / the warning below already shown (per model, not saved)
    _previous_predict_without_state: bool = False
    _warned_predict_without_state: bool = False

    def _warn_if_history_dropped(self, state: Any, episode_start: np.ndarray | None) -> None:
        """Warn once per model when ``predict`` is called again without ``state`` while L > 1 (the window is lost)."""
        without_state = state is None and not (episode_start is not None and bool(np.all(episode_start)))
        if (
            without_state
            and self._previous_predict_without_state
            and self.history_length > 1
            and not self._warned_predict_without_state
        ):
            self._warned_predict_without_state = True
            warnings.warn(
                f"EPR.predict() was called again without a state, with history_length={self.history_length}: each such "
                "call acts on a fresh window that holds only the current observation, so the history is dropped. "
                "Pass the state returned by the previous call and episode_start, as evaluate_policy does: "
                "`action, state = model.predict(obs, state=state, episode_start=episode_start)` "
                "(this warning is shown once per model).",
                UserWarning,
                stacklevel=3,
            )
        self._previous_predict_without_state = without_state

    # ------------------------------------------------------------------ learning
    def _representation_step(self) -> th.Tensor:
        """One extra update of f and g on eq. 18 with a fresh batch."""
        data = self.replay_buffer.sample(self.batch_size, env=self._vec_normalize_env)
        history = self.policy.history_features(data.observations, data.history_actions, data.history_mask)
        loss = self._representation_loss(history, data.actions, data.next_observations)
        self.policy.model_optimizer.zero_grad()
        loss.backward()
        self.policy.model_optimizer.step()
        return loss.detach()

    def _representation_loss(
        self, history: th.Tensor, actions: th.Tensor, next_observations: Any, f_normalized: th.Tensor | None = None
    ) -> th.Tensor:
        """Eq. 18 on a batch: positives g(o_{t+1}); negatives the batch's o_{t+1} plus extra buffer samples."""
        if f_normalized is None:
            f_normalized = self.policy.embed_history(history, actions)
        if isinstance(next_observations, dict):
            next_obs: Any = {key: value[:, -1] for key, value in next_observations.items()}
        else:
            next_obs = next_observations[:, -1]
        g_positive = self.policy.embed_observation(next_obs)
        g_negatives = g_positive
        if self.n_extra_negatives > 0:
            extra = self.replay_buffer.sample_observations(self.n_extra_negatives, env=self._vec_normalize_env)
            g_negatives = th.cat([g_positive, self.policy.embed_observation(extra)], dim=0)
        return representation_loss(f_normalized, g_positive, g_negatives, self.energy_lambda, self.normalization_coef)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers: list[th.optim.Optimizer] = [self.actor.optimizer, self.policy.critic_optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        update_learning_rate(self.policy.model_optimizer, self.model_lr_schedule(self._current_progress_remaining))
        self.logger.record("train/model_learning_rate", self.model_lr_schedule(self._current_progress_remaining))

        policy = self.policy
        model_modules = (policy.history_encoder, policy.observation_encoder, policy.features_extractor)
        logs: dict[str, list[th.Tensor]] = {key: [] for key in ("rep", "critic", "actor", "ent_coef", "ent_coef_loss")}
        bonus_logs: list[th.Tensor] = []

        for gradient_step in range(gradient_steps):
            for _ in range(self.representation_updates - 1):
                logs["rep"].append(self._representation_step())

            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[arg-type]
            if self.use_sde:
                self.actor.reset_noise()
            history = policy.history_features(data.observations, data.history_actions, data.history_mask)
            with th.no_grad():
                next_history = policy.history_features(
                    data.next_observations, data.next_history_actions, data.next_history_mask
                )

            # 1. Representation, eq. 18 (f~ is reused by the critic in the joint setting)
            f_normalized = policy.embed_history(history, data.actions)
            rep_loss = self._representation_loss(history, data.actions, data.next_observations, f_normalized)

            # 2. Entropy coefficient, as in SAC
            actions_pi, log_prob = self.actor.action_log_prob(policy.actor_input(history))
            log_prob = log_prob.reshape(-1, 1)
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                target_entropy = float(self.target_entropy)
                ent_coef_loss = -(self.log_ent_coef * (log_prob + target_entropy).detach()).mean()
                logs["ent_coef_loss"].append(ent_coef_loss.detach())
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            logs["ent_coef"].append(ent_coef.detach().reshape(()))

            # 3. Critic on phi, TD target from the target f and the target heads
            use_bonus = self.reward_bonus is not None and self.bonus_coef_value != 0.0
            lcb = use_bonus and self.value_penalty is not None
            with th.no_grad():
                # phi(x_t, a_t) from the target f: read by the bonus and, when detached, by the critic
                phi_target = (
                    policy.phi(policy.embed_history(history, data.actions, target=True))
                    if use_bonus or not self.critic_trains_encoder
                    else None
                )
                next_actions, next_log_prob = self.actor.action_log_prob(policy.actor_input(next_history))
                phi_next = policy.phi(policy.embed_history(next_history, next_actions, target=True))
                next_q = self.critic_target(phi_next).min(dim=1, keepdim=True).values
                rewards = data.rewards
                if use_bonus:
                    assert self.reward_bonus is not None and phi_target is not None
                    bonus = self.reward_bonus(phi_target)  # b(x_t, a_t); in "decay" mode it also feeds Sigma
                    bonus_logs.append(bonus.detach())
                    if lcb:  # LCB: Q^ = Q - beta b at the next action
                        assert self.value_penalty is not None
                        next_q = next_q + self.bonus_coef_value * self.value_penalty(phi_next).reshape(-1, 1)
                    else:  # UCB: r + beta b
                        rewards = rewards + self.bonus_coef_value * bonus.reshape(-1, 1)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = rewards + (1 - data.dones) * self.gamma * next_q

            phi = policy.phi(f_normalized) if self.critic_trains_encoder else phi_target
            assert phi is not None
            current_q = self.critic(phi)
            critic_loss = 0.5 * F.mse_loss(current_q, target_q.expand_as(current_q), reduction="none").mean(0).sum()
            logs["critic"].append(critic_loss.detach())
            logs["rep"].append(rep_loss.detach())

            policy.model_optimizer.zero_grad()
            policy.critic_optimizer.zero_grad()
            (rep_loss + critic_loss).backward()
            policy.model_optimizer.step()
            policy.critic_optimizer.step()

            # 4. Actor (Algorithm 1, step 7): soft actor-critic on the learned Q
            with _frozen(*model_modules, self.critic):
                phi_pi = policy.phi(
                    policy.embed_history(history.detach(), actions_pi, target=not self.critic_trains_encoder)
                )
                q_pi = self.critic(phi_pi).min(dim=1, keepdim=True).values
                if lcb:  # the actor maximises Q^ = Q - beta b(x_t, a), b differentiable in a (target f, as Sigma)
                    assert self.value_penalty is not None
                    phi_pi_target = (
                        policy.phi(policy.embed_history(history.detach(), actions_pi, target=True))
                        if self.critic_trains_encoder
                        else phi_pi
                    )
                    q_pi = q_pi + self.bonus_coef_value * self.value_penalty(phi_pi_target).reshape(-1, 1)
                actor_loss = (ent_coef * log_prob - q_pi).mean()
            logs["actor"].append(actor_loss.detach())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            # 5. Polyak updates
            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(policy.history_encoder.parameters(), policy.history_encoder_target.parameters(), self.model_tau)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        names = {
            "rep": "train/representation_loss",
            "critic": "train/critic_loss",
            "actor": "train/actor_loss",
            "ent_coef": "train/ent_coef",
            "ent_coef_loss": "train/ent_coef_loss",
        }
        for key, values in logs.items():
            if values:
                self.logger.record(names[key], th.stack(values).mean().item())
        if bonus_logs:
            bonuses = th.cat([b.reshape(-1) for b in bonus_logs])
            self.logger.record("train/bonus_mean", bonuses.mean().item())
            self.logger.record("train/bonus_max", bonuses.max().item())

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's, plus an OptimismBonusCallback when ``bonus_coef != 0`` and the user passed none."""
        if getattr(self, "bonus_coef", 0.0) != 0.0 and find_bonus_callback(callback) is None:
            bonus_callback = OptimismBonusCallback()
            if callback is None:
                callback = bonus_callback
            else:
                callback = [*callback, bonus_callback] if isinstance(callback, list) else [callback, bonus_callback]  # type: ignore[list-item]
        return super()._init_callback(callback, progress_bar)

    def learn_offline(
        self: SelfEPR,
        dataset: Any,
        gradient_steps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "EPR_offline",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        ood_penalty: bool = False,
    ) -> SelfEPR:
        """
        Train on a fixed dataset with the bonus subtracted (LCB, paper §3.1); the env is never stepped (only an
        EvalCallback you pass steps its own eval env). The replay buffer is replaced by the dataset.

        :param dataset: a Minari dataset (object or local id), the path of a buffer saved with
            ``save_replay_buffer``, or a dict / .npz path of observations, actions, rewards, terminations,
            truncations (see :mod:`sb3_epr.epr.offline`); it is checked before any training
        :param gradient_steps: number of gradient updates (``num_timesteps`` counts them; callbacks run after each)
        :param callback: callback(s) called after every update (e.g. EvalCallback; an OptimismBonusCallback of
            yours replaces the automatic one)
        :param log_interval: dump the logs every this many updates
        :param tb_log_name: the name of the run for TensorBoard logging
        :param reset_num_timesteps: whether or not to reset the current timestep number (used in logging)
        :param progress_bar: Display a progress bar using tqdm and rich.
        :param ood_penalty: with ``bonus_coef > 0``, also regress the critic heads on the policy's and uniform
            actions toward ``Q' - beta * b`` (PBRL's out-of-distribution target), on top of the LCB that train()
            applies as Q^ = Q - beta b at every action it reads (see :meth:`train`); off by default
        :return: the trained model
        """
        from sb3_epr.epr.offline import learn_offline

        return learn_offline(
            self, dataset, gradient_steps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar, ood_penalty
        )  # type: ignore[return-value]

    def learn(
        self: SelfEPR,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "EPR",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfEPR:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ------------------------------------------------------------------ saving
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor", "critic", "critic_target", "_rollout_window", "reward_bonus",
                "value_penalty", "_previous_predict_without_state", "_warned_predict_without_state"]

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        Save the model in a zip file (see ``BaseAlgorithm.save``), atomically: the zip is written to a temporary file
        in the same folder, which then replaces ``path``, so a failed save (full disk, crash) never destroys the
        previous file at ``path``.

        :param path: where to save (``.zip`` is added when the path has no suffix), or an open binary stream
        :param exclude: name of parameters that should be excluded in addition to the default ones
        :param include: name of parameters that might be excluded but should be included anyway
        """
        _atomic_write(path, "zip", lambda target: super(EPR, self).save(target, exclude=exclude, include=include))

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the replay buffer as a pickle file (see ``OffPolicyAlgorithm.save_replay_buffer``), atomically like
        :meth:`save`.

        :param path: where to save (``.pkl`` is added when the path has no suffix), or an open binary stream
        """
        _atomic_write(path, "pkl", super().save_replay_buffer)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "policy.critic_optimizer", "policy.model_optimizer"]
        if self.ent_coef_optimizer is not None:
            saved_pytorch_variables = ["log_ent_coef"]
            state_dicts.append("ent_coef_optimizer")
        else:
            saved_pytorch_variables = ["ent_coef_tensor"]
        return state_dicts, saved_pytorch_variables

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfEPR],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfEPR:
        """
        Load an EPR model from a zip file (see ``BaseAlgorithm.load``); a file that is not an EPR model raises
        a ``ValueError`` naming the problem before anything is rebuilt.
        """
        _check_epr_file(path)
        return super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
