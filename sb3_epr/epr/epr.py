"""
EPR: Energy-based Predictive Representations, as an SB3 off-policy algorithm.

:meth:`EPR.train` is Algorithm 1 (steps 4-7); each gradient step (:meth:`EPR.gradient_step`, which
``compile_update`` compiles whole, see :mod:`sb3_epr.common.compiled_update`) runs these named steps, in this order
(the equations are the functions of :mod:`sb3_epr.epr.losses`):

1. :meth:`EPR.representation_loss`: f~ = f(x_t, a_t)/||f|| from the online f, g(o_{t+1}) and the negatives
   g(o_i) -> eq. 18 (:func:`~sb3_epr.epr.losses.energy_contrastive_loss`);
2. :meth:`EPR.entropy_step`: SAC's entropy coefficient alpha_ent;
3. :meth:`EPR.td_target`: ``y = r + gamma (1 - done) (min_j Q'_j(phi'(x_{t+1}, a')) - alpha_ent log pi(a' | x_{t+1}))``
   (:func:`~sb3_epr.epr.losses.soft_td_target`), a' ~ pi(. | x_{t+1}), phi' from the target f, Q' the target
   heads. The bonus mode changes it: ``learn()`` is optimistic (UCB, the reward is r + beta b(x_t, a_t)),
   ``learn_offline()`` pessimistic (LCB in PEVI's form, Jin et al. 2021: Q^ = Q - beta b(x, a) at every action
   read, here ``min_j Q'_j - beta b``);
4. :func:`~sb3_epr.epr.losses.soft_q_loss` on phi(f~(x_t, a_t)) (the online f, "joint",
   ``critic_trains_encoder=True``; or the target f with gradients stopped), then one step of f, g and the critic
   heads on eq. 18 + the TD loss;
5. :meth:`EPR.actor_loss`: ``alpha_ent log pi(a | x_t) - Q^(x_t, a)`` (:func:`~sb3_epr.epr.losses.soft_actor_loss`),
   a ~ pi(. | x_t), Q^ = min_j Q_j, minus beta b(x_t, a) under the LCB, then one step of the actor;
6. :meth:`EPR.polyak_updates` of the critic heads (``tau``) and of f (``model_tau``).

The optimizer and Polyak steps go through :class:`~sb3_epr.common.update_steps.UpdateSteps`, eager or compiled.
"""

import copy
import functools
import io
import pathlib
import warnings
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, update_learning_rate
from stable_baselines3.sac.policies import Actor

from sb3_epr.common.atomic_files import atomic_write
from sb3_epr.common.bonus import BONUS_DEFAULTS, BonusMode, BonusSettings, BonusState, ConfidenceBonusCallback, EllipticalBonus
from sb3_epr.common.buffers import DictHistoryReplayBuffer, HistoryReplayBuffer, HistoryReplayBufferSamples
from sb3_epr.common.compiled_update import CompiledAdam, CompiledUpdate, compile_kwargs
from sb3_epr.common.history import HistoryState, HistoryWindow
from sb3_epr.common.update_steps import EagerSteps, UpdateSteps
from sb3_epr.common.vec_env import watch_subproc_workers
from sb3_epr.epr import diagnostics, offline
from sb3_epr.epr.arguments import (
    ALGORITHM_POLICY_ARGUMENTS,
    check_arguments,
    check_policy_kwargs,
    check_target_min_heads,
)
from sb3_epr.epr.finite_guard import FiniteStateGuard
from sb3_epr.epr.losses import energy_contrastive_loss, scale_gradient, soft_actor_loss, soft_q_loss, soft_td_target
from sb3_epr.epr.model_files import check_epr_file
from sb3_epr.epr.policies import CnnPolicy, EPRPolicy, MlpPolicy, MultiInputPolicy, RandomFeatureCritic
from sb3_epr.epr.train_logs import TrainLogs
from sb3_epr.epr.usage_checks import OnceWarnings, check_observations

SelfEPR = TypeVar("SelfEPR", bound="EPR")

# EPR's tuned configuration, "three heads, two steps" (chosen on the tuning envs: see the tuning page): three critic
# heads, each with its own f, policy defaults given under the user's policy_kwargs, the full TD gradient into f, and
# two gradient steps per env step (DEFAULT_GRADIENT_STEPS, the constructor's default). The critic defaults apply without the
# elliptical bonus (bonus_coef = 0), where they were tuned; with it the critic is the paper's (twin heads on one f,
# on whose phi Sigma is built). Each model saves the policy defaults it was built with (``default_policy_kwargs``),
# its gradient scale and its gradient_steps, so that a saved model keeps them when these change.
DEFAULT_POLICY_KWARGS: dict[str, Any] = {"encoder_per_head": True, "n_critics": 3}
DEFAULT_GRADIENT_STEPS = 2  # the configuration's updates per env step (with train_freq=1); SAC's default is 1
PAPER_CRITIC_ENCODER_GRAD_SCALE = 1.0  # the paper's joint training: the full TD gradient into f
# The paper's critic as policy_kwargs: twin heads on one shared f (the policy's own defaults, named so that they
# win over DEFAULT_POLICY_KWARGS)
PAPER_CRITIC_POLICY_KWARGS: dict[str, Any] = {"encoder_per_head": False, "n_critics": 2}

# The values of the attributes that a model file may not hold (older files): the behaviour before each existed
_ABSENT_ATTRIBUTE_VALUES: dict[str, Any] = {
    "diagnostics_interval": 500,
    "critic_encoder_grad_scale": PAPER_CRITIC_ENCODER_GRAD_SCALE,
    "default_policy_kwargs": {},
}

# Attributes that older model files hold and that the model no longer reads (dropped when such a file loads)
_STALE_ATTRIBUTES = ("_has_elliptical_bonus", "_bonus_mode", "_bonus_attached", "_bonus_beta")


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
    :param gradient_steps: How many gradient steps to do after each rollout (-1: as many as env steps collected).
        2, the default, is two updates of Algorithm 1's steps 4-7 per env step (with ``train_freq=1``), chosen on the
        tuning envs; SAC's default is 1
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
    :param policy_kwargs: additional arguments to be passed to the policy on creation (e.g. ``net_arch``), over
        EPR's policy defaults (``encoder_per_head=True, n_critics=3`` unless the bonus is on;
        ``encoder_per_head=False, n_critics=2`` gives the paper's twin heads on one shared f)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators (it also fixes the random directions omega)
    :param device: Device (cpu, cuda, ...) on which the code should be run
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    :param history_length: L, the number of observations in the window x_t (1: the MDP case)
    :param embedding_dim: d, the size of f(x, a) and g(o)
    :param n_random_features: n, the number of random directions omega_i ~ N(0, s^2 I_d) of eq. 9 (s: the policy's
        ``random_feature_scale``, the paper's 1)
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
        non-zero, an :class:`~sb3_epr.common.bonus.ConfidenceBonusCallback` is attached automatically
    :param bonus_ridge: lambda_b > 0 of Sigma = lambda_b I + sum_i phi_i phi_i^T
    :param bonus_refresh_interval: K, gradient updates between two refreshes of Sigma and its Cholesky factor
        (after a warm-up of refreshes at 1, 2, 4, ... updates, while f moves fastest)
    :param bonus_sigma_mode: how Sigma follows the drifting phi: ``"rebuild"`` (default: from scratch every K updates
        with the current target f over the buffer, eq. 19 as written and count-based) or ``"decay"`` (decayed
        accumulation of the replayed batches); see :class:`~sb3_epr.common.bonus.ConfidenceBonusCallback`
    :param bonus_decay: the decay of Sigma per update in ``"decay"`` mode
    :param bonus_rebuild_samples: M, the most buffer transitions a rebuild reads (weighted N / M when N > M)
    :param bonus_schedule: beta's schedule: ``"constant"`` or ``"linear"`` (down to 0 at the end of the run)
    :param compile_update: False (default): the eager gradient step. True, or a dict of ``torch.compile``
        arguments (merged over ``fullgraph=True, dynamic=False``; e.g. ``dict(mode="reduce-overhead")`` for CUDA
        graphs on a GPU): the whole gradient step (:meth:`gradient_step`) is compiled into one graph, with the same
        numbers as eager within float round-off. Compiling costs time once per process (see the docs for when it
        pays); it is saved with the model, and where the compiler does not work the step runs eagerly, with a warning
    :param diagnostics_interval: with ``verbose >= 1``, log :meth:`diagnose` (contrastive accuracy, eq. 18's terms,
        phi's effective rank, the gradient norms into f, the twin heads' gap) as ``train/`` keys every this many
        gradient steps, on the last batch (0: never). It is read-only and leaves training unchanged
    :param critic_encoder_grad_scale: with ``critic_trains_encoder=True``, the factor in (0, 1] on the gradient
        that the TD loss sends into f (1, the default: the full joint gradient, as in the paper; the forward pass
        is unchanged). Eq. 18's gradient is not scaled. A smaller factor keeps f closer to its predictive
        objective; with an f per head, 0.1 and 0.3 scored below 1.0 on the tuning env (see the docs' tuning page)
    :param target_min_heads: M, the number of target heads that the TD target's minimum runs over: None (default)
        takes all of them (clipped double Q, min_j Q'_j); M < n_critics draws M of the heads at random, without
        replacement, at each gradient step (REDQ's in-target minimisation), a less pessimistic target. The actor's
        loss keeps the minimum over every head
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
        gradient_steps: int = DEFAULT_GRADIENT_STEPS,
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
        bonus_coef: float = BONUS_DEFAULTS.coef,
        bonus_ridge: float = BONUS_DEFAULTS.ridge,
        bonus_refresh_interval: int = BONUS_DEFAULTS.refresh_interval,
        bonus_sigma_mode: str = BONUS_DEFAULTS.sigma_mode,
        bonus_decay: float = BONUS_DEFAULTS.decay,
        bonus_rebuild_samples: int = BONUS_DEFAULTS.rebuild_samples,
        bonus_schedule: str = "constant",
        compile_update: bool | dict[str, Any] = False,
        diagnostics_interval: int = 500,
        critic_encoder_grad_scale: float = PAPER_CRITIC_ENCODER_GRAD_SCALE,
        target_min_heads: int | None = None,
    ):
        BonusSettings(  # checks every bonus argument before anything is built
            bonus_coef, bonus_ridge, bonus_refresh_interval, bonus_sigma_mode, bonus_decay, bonus_rebuild_samples,
            bonus_schedule,
        )
        check_arguments(
            history_length=history_length, embedding_dim=embedding_dim, n_random_features=n_random_features,
            buffer_size=buffer_size, batch_size=batch_size, representation_updates=representation_updates,
            n_extra_negatives=n_extra_negatives, normalization_coef=normalization_coef, model_tau=model_tau, tau=tau,
            random_action_prob=random_action_prob, target_update_interval=target_update_interval, gamma=gamma,
            energy_lambda=energy_lambda, learning_rate=learning_rate, model_learning_rate=model_learning_rate,
            ent_coef=ent_coef, target_entropy=target_entropy, train_freq=train_freq, gradient_steps=gradient_steps,
            learning_starts=learning_starts, diagnostics_interval=diagnostics_interval,
            critic_encoder_grad_scale=critic_encoder_grad_scale, target_min_heads=target_min_heads,
        )
        check_policy_kwargs(policy_kwargs)
        if compile_kwargs(compile_update) is not None and use_sde:
            # gSDE keeps its noise matrix, with its autograd graph, on the actor between calls: the compiler
            # cannot take gradients through a graph made outside the compiled step
            raise ValueError("compile_update does not support use_sde=True (gSDE); use the eager step")
        super().__init__(
            policy, env, learning_rate, buffer_size, learning_starts, batch_size, tau, gamma, train_freq, gradient_steps,
            action_noise, replay_buffer_class=replay_buffer_class, replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage, policy_kwargs=policy_kwargs, stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log, verbose=verbose, device=device, seed=seed, use_sde=use_sde,
            sde_sample_freq=sde_sample_freq, use_sde_at_warmup=use_sde_at_warmup,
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
        self.bonus_coef = float(bonus_coef)
        self.bonus_ridge = float(bonus_ridge)
        self.bonus_refresh_interval = int(bonus_refresh_interval)
        self.bonus_sigma_mode = bonus_sigma_mode
        self.bonus_decay = float(bonus_decay)
        self.bonus_rebuild_samples = int(bonus_rebuild_samples)
        self.bonus_schedule = bonus_schedule
        self.compile_update = compile_update
        self.diagnostics_interval = int(diagnostics_interval)
        self.critic_encoder_grad_scale = float(critic_encoder_grad_scale)
        self.target_min_heads = None if target_min_heads is None else int(target_min_heads)
        self.default_policy_kwargs = dict(DEFAULT_POLICY_KWARGS)
        self._init_runtime_state()
        if _init_setup_model:
            self._setup_model()

    def _init_runtime_state(self) -> None:
        """The state a model builds for itself and never saves (see :meth:`_excluded_save_params`)."""
        # Sigma (saved with the model's parameters), beta, and the mode that gives beta's sign (see common.bonus)
        self.bonus_state = BonusState(self.n_random_features)
        self._rollout_window: HistoryWindow | None = None  # the per-env window x_t while learn() collects
        self._offline_source = offline.OfflineSource()  # what learn_offline() read into the replay buffer
        self._compiled_update: CompiledUpdate | None = None  # built at the first train() call
        self._finite_guard = FiniteStateGuard()
        self._once_warnings = OnceWarnings()

    def _check_action_space(self) -> None:
        action_space = getattr(self, "action_space", None)
        if action_space is not None and not isinstance(action_space, spaces.Box):
            raise TypeError(
                f"EPR is for continuous control and needs a gymnasium.spaces.Box action space, got {action_space}"
            )

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        self._check_action_space()
        for name in _STALE_ATTRIBUTES:
            self.__dict__.pop(name, None)
        if self.replay_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            self.replay_buffer_class = DictHistoryReplayBuffer if is_dict else HistoryReplayBuffer
        if not issubclass(self.replay_buffer_class, HistoryReplayBuffer):
            raise TypeError(
                f"EPR needs a HistoryReplayBuffer (it samples history windows), got {self.replay_buffer_class.__name__}"
            )
        self.replay_buffer_kwargs = {**self.replay_buffer_kwargs, "history_length": self.history_length}
        if self.policy_kwargs.get("encoder_per_head") and self.bonus_coef != 0.0:
            raise ValueError(
                "policy_kwargs encoder_per_head=True does not work with the elliptical bonus (bonus_coef > 0): Sigma "
                "is built on one phi; use bonus_coef=0 or the shared f"
            )
        # The policy is built with the model's defaults, the user's policy_kwargs over them, and the algorithm-level
        # ones; self.policy_kwargs keeps (and saves) only the user's, so that load(path, policy_kwargs=...) accepts
        # the kwargs the model was made with
        user_policy_kwargs = self.policy_kwargs
        defaults = dict(self.default_policy_kwargs)
        if self.bonus_coef != 0.0:
            defaults = {}  # the paper's critic: Sigma is built on one phi, so the twin heads share f
        algorithm_kwargs = self._algorithm_policy_kwargs(user_policy_kwargs)
        self.policy_kwargs = {**defaults, **user_policy_kwargs, **algorithm_kwargs}
        try:
            super()._setup_model()
        finally:
            self.policy_kwargs = user_policy_kwargs
        self._create_aliases()
        check_target_min_heads(self.target_min_heads, self.critic.n_critics)
        # Sigma = lambda_b I until a ConfidenceBonusCallback builds it (or load() fills in the saved one)
        sigma = EllipticalBonus(self.n_random_features, self.bonus_ridge, device=self.device) if self.bonus_coef else None
        unsupported = None
        if self.policy.encoder_per_head:
            unsupported = (
                "The elliptical bonus needs one phi shared by the critic heads (Sigma is built on it), and this model "
                "has an f per critic head (EPR's default when bonus_coef = 0). Build the model with bonus_coef > 0 "
                "(beta, for learn() and learn_offline()), or with policy_kwargs=dict(encoder_per_head=False)"
            )
        self.bonus_state = BonusState(self.n_random_features, sigma, unsupported)
        self._compiled_update = None  # rebuilt on the new modules at the next train() call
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

    def _algorithm_policy_kwargs(self, user_policy_kwargs: dict[str, Any]) -> dict[str, Any]:
        """
        The policy arguments that come from EPR's own arguments (they override the user's ``policy_kwargs``).

        :param user_policy_kwargs: the ``policy_kwargs`` given by the user
        """
        extra: dict[str, Any] = {name: getattr(self, name) for name in ALGORITHM_POLICY_ARGUMENTS}
        if "optimizer_kwargs" not in user_policy_kwargs and self.device.type in ("cpu", "cuda"):
            # Fused Adam: one kernel per step instead of a loop over the parameters (faster updates, most at the
            # paper's sizes); pass optimizer_kwargs={} in policy_kwargs to opt out
            extra["optimizer_kwargs"] = {"fused": True}
        return extra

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
        replay_buffer = getattr(self, "replay_buffer", None)
        if env_resets and replay_buffer is not None:
            # The episodes in the buffer end here, cut (truncated): with optimize_memory_usage their next
            # observations must be kept aside before the first step of the new episodes overwrites them
            replay_buffer.truncate_episodes()
        with warnings.catch_warnings():
            # SB3 warns that it marks the last stored step done when optimize_memory_usage is on; EPR's buffer
            # already ended that episode exactly (truncate_episodes above)
            warnings.filterwarnings("ignore", message="The last trajectory in the replay buffer will be truncated")
            total_timesteps, callback = super()._setup_learn(
                total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
            )
        if env_resets:
            check_observations(self._last_obs, "reset observation")  # type: ignore[arg-type]
        if env_resets or self._rollout_window is None:
            # A new episode starts in every env: the buffer must not join it to the previous step
            self.replay_buffer.start_new_episodes()
            assert self.env is not None
            self._rollout_window = HistoryWindow(
                self.observation_space, self.action_space, self.history_length, self.env.num_envs  # type: ignore[arg-type]
            )
            self._rollout_window.reset(self._last_obs)  # type: ignore[arg-type]
        return total_timesteps, callback

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's, plus a ConfidenceBonusCallback when ``bonus_coef != 0`` (it steps aside if you passed one)."""
        self.bonus_state.detach()
        if self.bonus_coef != 0.0:
            automatic = ConfidenceBonusCallback(fallback=True)
            if callback is None:
                callback = automatic
            else:
                callback = [*callback, automatic] if isinstance(callback, list) else [callback, automatic]  # type: ignore[list-item]
        return super()._init_callback(callback, progress_bar)

    # ------------------------------------------------------------------ acting
    @property
    def rollout_window(self) -> HistoryWindow | None:
        """The per-env window x_t that the actor reads while ``learn()`` collects (None before the first run)."""
        return self._rollout_window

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
        if np.any(dones):  # new_obs holds the first observation of the next episode there (auto-reset)
            check_observations(new_obs, "reset observation", np.asarray(dones, dtype=bool))
        self._once_warnings.check_rewards(reward)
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
        self._once_warnings.check_predict_state(state, episode_start, self.history_length)
        return self.policy.predict(observation, state, episode_start, deterministic)

    # ------------------------------------------------------------------ learning: Algorithm 1, steps 4-7
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """``gradient_steps`` gradient steps of Algorithm 1 (steps 4-7), each on a fresh batch of windows."""
        self.policy.set_training_mode(True)
        self._update_learning_rates()
        mode, beta = self.bonus_state.active_mode, self.bonus_state.beta
        eager_steps = self._eager_steps()
        step: Any = functools.partial(self.gradient_step, eager_steps)
        beta_arg: float | th.Tensor = beta
        if compile_kwargs(self.compile_update) is not None:
            step, beta_arg = self._compiled_step(), self._compiled_beta.fill_(beta)
        self._finite_guard.keep(*self._state_tensors())
        logs = TrainLogs()
        gradient_step = 0
        try:
            for gradient_step in range(gradient_steps):
                for _ in range(self.representation_updates - 1):  # extra (f, g) updates on eq. 18 (eager)
                    data = self.sample_batch(self.batch_size)
                    logs.add("representation_loss", self.representation_step(eager_steps, data))
                data = self.sample_batch(batch_size)
                extra = self.sample_extra_negatives()
                update_heads = gradient_step % self.target_update_interval == 0
                logs.extend(step(data, extra, update_heads, mode, beta_arg))
        except ValueError as error:  # torch's distributions refuse NaN parameters before any loss exists
            self._finite_guard.check_error(error, self._n_updates, gradient_step)
            raise
        self._finite_guard.check_updates(logs, self._n_updates, gradient_steps)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        logs.record(self.logger)
        interval = self.diagnostics_interval
        if self.verbose >= 1 and interval > 0 and self._n_updates // interval > (self._n_updates - gradient_steps) // interval:
            for name, value in self.diagnose(data).items():
                self.logger.record(f"train/{name}", value)

    def gradient_step(
        self,
        steps: UpdateSteps,
        data: HistoryReplayBufferSamples,
        extra_observations: Any,
        update_target_heads: bool,
        mode: BonusMode,
        beta: float | th.Tensor,
    ) -> TrainLogs:
        """
        One gradient step of Algorithm 1 (steps 4-7) on a batch; ``compile_update`` compiles exactly this function.

        :param steps: the optimizer and Polyak steps (eager, or those of the compiled step)
        :param data: the batch of windows
        :param extra_observations: the extra negatives o_i ~ p(o) of eq. 18 (None when ``n_extra_negatives=0``)
        :param update_target_heads: whether the target critic heads move this step (``target_update_interval``)
        :param mode: the bonus mode
        :param beta: beta >= 0
        :return: the step's logs (detached tensors)
        """
        logs = TrainLogs()  # a new one each step: the compiled step's inputs do not change from step to step
        policy = self.policy
        history, next_history = self.encode_windows(data)
        # 4. representation: f~(x_t, a_t) from the online f, eq. 18 (f~ is also the critic's in the joint form)
        f_normalized = policy.embed_history(history, data.actions)
        model_loss = self.representation_loss(f_normalized, data.next_observations, extra_observations)
        actions_pi, log_prob = self.actor.action_log_prob(policy.actor_input(history))
        log_prob = log_prob.reshape(-1, 1)
        ent_coef = self.entropy_step(steps, log_prob, logs)
        # 5-6. critic on phi with the TD target of the mode (no bonus, UCB or LCB); phi(x_t, a_t) from the target f
        # feeds the bonus and the detached critic
        with th.no_grad():
            reads_target_phi = mode != "none" or not self.critic_trains_encoder
            phi_target = policy.phi(history, data.actions, target=True) if reads_target_phi else None
        target_q = self.td_target(data, next_history, ent_coef, phi_target, mode, beta, logs)
        phi: th.Tensor | None = phi_target
        if self.critic_trains_encoder:
            phi = policy.random_features(scale_gradient(f_normalized, self.critic_encoder_grad_scale))
        assert phi is not None
        critic_loss = soft_q_loss(self.critic(phi), target_q)
        steps.step(model_loss + critic_loss, "model", "critic")  # f, g (and the features extractor), the heads
        # 7. soft actor-critic on the learned Q (Q^ = Q - beta b under the LCB)
        actor_loss = self.actor_loss(steps, history, actions_pi, log_prob, ent_coef, mode, beta)
        steps.step(actor_loss, "actor")
        self.polyak_updates(steps, update_target_heads)
        logs.add("representation_loss", model_loss.detach())
        logs.add("critic_loss", critic_loss.detach())
        logs.add("actor_loss", actor_loss.detach())
        return logs

    def sample_batch(self, batch_size: int) -> HistoryReplayBufferSamples:
        """A batch of windows from the replay buffer (normalised like the env, if it is a VecNormalize)."""
        return self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)

    def sample_extra_negatives(self) -> Any:
        """``n_extra_negatives`` observations o_i ~ p(o) from the buffer (None when there are none)."""
        if self.n_extra_negatives == 0:
            return None
        return self.replay_buffer.sample_observations(self.n_extra_negatives, env=self._vec_normalize_env)

    def encode_windows(self, data: HistoryReplayBufferSamples) -> tuple[th.Tensor, th.Tensor]:
        """The window features of x_t and (without gradient) of x_{t+1}; new gSDE noise when ``use_sde``."""
        if self.use_sde:
            self.actor.reset_noise()
        history = self.policy.history_features(data.observations, data.history_actions, data.history_mask)
        with th.no_grad():
            next_history = self.policy.history_features(
                data.next_observations, data.next_history_actions, data.next_history_mask
            )
        return history, next_history

    def next_observation_embeddings(
        self, next_observations: Any, extra_observations: Any = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        g(o_{t+1}) of each row, ``(B, d)``, and g(o_i) of eq. 18's m negatives, ``(m, d)``: the batch's o_{t+1}
        first, then ``n_extra_negatives`` observations from the buffer.

        :param next_observations: the windows x_{t+1} (their last step is o_{t+1})
        :param extra_observations: the extra negatives (None: sampled here when ``n_extra_negatives > 0``)
        """
        if isinstance(next_observations, dict):
            next_obs: Any = {key: value[:, -1] for key, value in next_observations.items()}
        else:
            next_obs = next_observations[:, -1]
        g_positive = self.policy.embed_observation(next_obs)
        g_negatives = g_positive
        if self.n_extra_negatives > 0:
            extra = self.sample_extra_negatives() if extra_observations is None else extra_observations
            g_negatives = th.cat([g_positive, self.policy.embed_observation(extra)], dim=0)
        return g_positive, g_negatives

    def representation_loss(
        self, f_normalized: th.Tensor, next_observations: Any, extra_observations: Any = None
    ) -> th.Tensor:
        """
        Eq. 18 on a batch: the positive g(o_{t+1}) of each row; the negatives the batch's o_{t+1} and
        ``n_extra_negatives`` observations o_i ~ p(o) from the buffer.

        :param f_normalized: f~(x_t, a_t), ``(B, d)``
        :param next_observations: the windows x_{t+1} (their last step is o_{t+1})
        :param extra_observations: the extra negatives (None: sampled here when ``n_extra_negatives > 0``)
        """
        g_positive, g_negatives = self.next_observation_embeddings(next_observations, extra_observations)
        return energy_contrastive_loss(f_normalized, g_positive, g_negatives, self.energy_lambda, self.normalization_coef)

    def representation_step(self, steps: UpdateSteps, data: HistoryReplayBufferSamples) -> th.Tensor:
        """One extra update of f and g on eq. 18 alone (``representation_updates > 1``)."""
        history = self.policy.history_features(data.observations, data.history_actions, data.history_mask)
        loss = self.representation_loss(self.policy.embed_history(history, data.actions), data.next_observations)
        steps.step(loss, "model")
        return loss.detach()

    def entropy_step(self, steps: UpdateSteps, log_prob: th.Tensor, logs: TrainLogs) -> th.Tensor:
        """SAC's entropy coefficient alpha_ent: one step on -log(alpha) (log pi + target entropy) when learned."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            ent_coef = self.ent_coef_tensor
        else:
            ent_coef = th.exp(self.log_ent_coef.detach())
            ent_coef_loss = -(self.log_ent_coef * (log_prob + float(self.target_entropy)).detach()).mean()
            logs.add("ent_coef_loss", ent_coef_loss.detach())
            steps.step(ent_coef_loss, "ent_coef")
        logs.add("ent_coef", ent_coef.detach().reshape(()))
        return ent_coef

    @th.no_grad()
    def td_target(
        self,
        data: HistoryReplayBufferSamples,
        next_history: th.Tensor,
        ent_coef: th.Tensor,
        phi_target: th.Tensor | None,
        mode: BonusMode,
        beta: float | th.Tensor,
        logs: TrainLogs | None = None,
    ) -> th.Tensor:
        """
        The TD target y, ``(B, 1)``, from the target f and the target heads, a' ~ pi(. | x_{t+1}):

        - ``"none"``: ``y = r + gamma (1 - done) (min_j Q'_j(phi'(x', a')) - alpha_ent log pi(a' | x'))``;
        - ``"optimistic"`` (UCB, ``learn()``): the reward is ``r + beta b(x_t, a_t)``;
        - ``"pessimistic"`` (LCB, ``learn_offline()``): the target plans with Q^ = Q - beta b at the next action,
          ``min_j Q'_j - beta b(x', a')`` (PEVI's form of ``r - beta b``).

        :param data: the batch
        :param next_history: the window features of x_{t+1}
        :param ent_coef: alpha_ent
        :param phi_target: phi(x_t, a_t) from the target f (needed by the bonus modes)
        :param mode: the bonus mode
        :param beta: beta >= 0 (a 0-d tensor in the compiled step)
        :param logs: where to log the bonus of the batch
        """
        next_actions, next_log_prob = self.actor.action_log_prob(self.policy.actor_input(next_history))
        phi_next = self.policy.phi(next_history, next_actions, target=True)
        next_q = self.target_minimum(self.critic_target(phi_next))
        rewards = data.rewards
        if mode != "none":
            bonus = self.bonus_state.elliptical_bonus
            if bonus is None or phi_target is None:
                raise RuntimeError(f"The {mode} TD target needs the elliptical bonus and phi(x_t, a_t)")
            bonus.observe(phi_target)  # "decay" mode: Sigma also accumulates the replayed batch
            bonus_t = bonus(phi_target).reshape(-1, 1)  # b(x_t, a_t)
            if logs is not None:
                logs.add_bonus(bonus_t)
            if mode == "optimistic":
                rewards = rewards + beta * bonus_t
            else:
                next_q = next_q - beta * bonus(phi_next).reshape(-1, 1)
        return soft_td_target(rewards, data.dones, next_q, next_log_prob.reshape(-1, 1), ent_coef, self.gamma)

    def target_minimum(self, next_q_heads: th.Tensor) -> th.Tensor:
        """
        The TD target's ``min_j Q'_j``, ``(B, 1)``: over every head, or with ``target_min_heads = M`` over M heads
        drawn at random without replacement (one draw for the whole batch, at each call).

        :param next_q_heads: Q'_j(phi'(x', a')) of every target head, ``(B, n_critics)``
        """
        n_heads = next_q_heads.shape[1]
        if self.target_min_heads is not None and self.target_min_heads < n_heads:
            heads = th.randperm(n_heads, device=next_q_heads.device)[: self.target_min_heads]
            next_q_heads = next_q_heads.index_select(1, heads)
        return next_q_heads.min(dim=1, keepdim=True).values

    def actor_loss(
        self,
        steps: UpdateSteps,
        history: th.Tensor,
        actions_pi: th.Tensor,
        log_prob: th.Tensor,
        ent_coef: th.Tensor,
        mode: BonusMode,
        beta: float | th.Tensor,
    ) -> th.Tensor:
        """
        ``mean(alpha_ent log pi(a | x_t) - Q^(x_t, a))``, a ~ pi(. | x_t), with the encoders and the critic frozen:
        Q^ = min_j Q_j, and under the LCB Q^ = min_j Q_j - beta b(x_t, a), b differentiable in a (target f, as
        Sigma), which pushes the actor away from actions the data do not cover.

        :param steps: the update steps (they freeze the encoders and the critic)
        :param history: the window features of x_t
        :param actions_pi: a ~ pi(. | x_t), with the actor's graph
        :param log_prob: log pi(a | x_t), ``(B, 1)``
        :param ent_coef: alpha_ent
        :param mode: the bonus mode (only ``"pessimistic"`` changes the actor)
        :param beta: beta >= 0
        """
        policy = self.policy
        history = history.detach()
        with steps.frozen(policy.history_encoder, policy.observation_encoder, policy.features_extractor, self.critic):
            phi_pi = policy.phi(history, actions_pi, target=not self.critic_trains_encoder)
            q_pi = self.critic(phi_pi).min(dim=1, keepdim=True).values
            if mode == "pessimistic":
                bonus = self.bonus_state.elliptical_bonus
                assert bonus is not None, "the pessimistic actor needs the elliptical bonus"
                phi_pi_target = policy.phi(history, actions_pi, target=True) if self.critic_trains_encoder else phi_pi
                q_pi = q_pi - beta * bonus(phi_pi_target, differentiable=True).reshape(-1, 1)
            return soft_actor_loss(log_prob, q_pi, ent_coef)

    def polyak_updates(self, steps: UpdateSteps, update_target_heads: bool) -> None:
        """Target heads <- ``tau`` (every ``target_update_interval`` steps), target f <- ``model_tau``."""
        policy = self.policy
        if update_target_heads:
            steps.polyak(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        steps.polyak(policy.history_encoder.parameters(), policy.history_encoder_target.parameters(), self.model_tau)

    def _optimizers(self) -> dict[str, th.optim.Optimizer]:
        """The optimizers of a gradient step, by the names the steps use."""
        optimizers = {"model": self.policy.model_optimizer, "critic": self.policy.critic_optimizer}
        optimizers["actor"] = self.actor.optimizer
        if self.ent_coef_optimizer is not None:
            optimizers["ent_coef"] = self.ent_coef_optimizer
        return optimizers

    def _eager_steps(self) -> EagerSteps:
        return EagerSteps(self._optimizers())

    def _compiled_step(self) -> CompiledUpdate:
        """
        The compiled :meth:`gradient_step`, built at the first call (and again if an optimizer's state was replaced,
        e.g. by ``set_parameters``); the learning rates are copied into it at every call.
        """
        if self._compiled_update is None or not self._compiled_adam.is_current():  # type: ignore[has-type]
            kwargs = compile_kwargs(self.compile_update)
            assert kwargs is not None
            self._compiled_adam = CompiledAdam(self._optimizers())  # creates Adam's state now (the step updates it)
            self._compiled_beta = th.zeros((), device=self.device)
            self._compiled_update = CompiledUpdate(
                self.gradient_step, kwargs, self._compiled_adam, self._eager_steps, copy_outputs=TrainLogs.cloned
            )
        self._compiled_adam.refresh()
        return self._compiled_update

    @property
    def update_is_compiled(self) -> bool:
        """Whether train() runs the compiled step (False before the first train() call and after a fallback)."""
        return self._compiled_update is not None and self._compiled_update.compiled is not None

    def _update_learning_rates(self) -> None:
        optimizers: list[th.optim.Optimizer] = [self.actor.optimizer, self.policy.critic_optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        model_lr = self.model_lr_schedule(self._current_progress_remaining)
        update_learning_rate(self.policy.model_optimizer, model_lr)
        self.logger.record("train/model_learning_rate", model_lr)

    def _state_tensors(self) -> tuple[list[th.Tensor], list[th.optim.Optimizer]]:
        """The tensors and optimizers that a train() call changes (what the finite-state guard keeps)."""
        tensors = [*self.policy.parameters(), *self.policy.buffers()]
        if self.log_ent_coef is not None:
            tensors.append(self.log_ent_coef)
        if self.bonus_state.elliptical_bonus is not None:
            tensors.extend(self.bonus_state.elliptical_bonus.buffers())
        return tensors, list(self._optimizers().values())

    def diagnose(self, data: HistoryReplayBufferSamples | None = None) -> dict[str, float]:
        """
        Read-only diagnostics of the representation and the critic on a batch: no parameter moves and the random
        generators are restored (see :func:`~sb3_epr.epr.diagnostics.batch_diagnostics` for each value).

        :param data: the batch (default: a fresh one of ``batch_size`` from the buffer)
        :return: name -> value
        """
        policy = self.policy
        with diagnostics.preserved_rng(self.device):
            data = self.sample_batch(self.batch_size) if data is None else data
            history = policy.history_features(data.observations, data.history_actions, data.history_mask)
            with th.no_grad():
                next_history = policy.history_features(
                    data.next_observations, data.next_history_actions, data.next_history_mask
                )
            f_normalized = policy.embed_history(history, data.actions)
            g_positive, g_negatives = self.next_observation_embeddings(data.next_observations)
            ent_coef = self.ent_coef_tensor if self.log_ent_coef is None else th.exp(self.log_ent_coef.detach())
            target_q = self.td_target(data, next_history, ent_coef, None, "none", 0.0)
            return diagnostics.batch_diagnostics(
                policy, f_normalized, g_positive, g_negatives, target_q, ent_coef, self.energy_lambda,
                self.normalization_coef, self.critic_encoder_grad_scale if self.critic_trains_encoder else None,
            )

    # ------------------------------------------------------------------ the bonus (BonusHost, see common.bonus)
    @property
    def bonus_settings(self) -> BonusSettings:
        """The model's bonus settings (its ``bonus_*`` arguments)."""
        return BonusSettings(
            coef=self.bonus_coef,
            ridge=self.bonus_ridge,
            refresh_interval=self.bonus_refresh_interval,
            sigma_mode=self.bonus_sigma_mode,
            decay=self.bonus_decay,
            rebuild_samples=self.bonus_rebuild_samples,
            schedule=self.bonus_schedule,
        )

    @property
    def elliptical_bonus(self) -> EllipticalBonus | None:
        """Sigma and the bonus b it defines (saved with the model), or None: ``bonus_state.elliptical_bonus``."""
        return self.bonus_state.elliptical_bonus

    @property
    def num_updates(self) -> int:
        """Gradient updates done so far."""
        return self._n_updates

    @property
    def progress_remaining(self) -> float:
        """From 1 at the start of a run to 0 at its end."""
        return self._current_progress_remaining

    @property
    def updates_begun(self) -> bool:
        """Whether gradient updates run from now on (after the random warm-up online, at once offline)."""
        return self.bonus_state.mode == "pessimistic" or self.num_timesteps > self.learning_starts

    @th.no_grad()
    def bonus_features_of_buffer(self, max_samples: int) -> tuple[list[th.Tensor], float]:
        """
        phi(x_i, a_i) from the target f (as the TD target reads it) of the stored transitions, for Sigma.

        :param max_samples: M: every transition when there are at most M, otherwise M drawn uniformly
        :return: the chunks of phi, and the weight N / M of each row (1.0 when all are read)
        """
        chunks, weight = self.replay_buffer.stored_transitions(max_samples, env=self._vec_normalize_env)
        policy = self.policy
        was_training = policy.training
        policy.set_training_mode(False)
        features = [
            policy.phi(policy.history_features(s.observations, s.history_actions, s.history_mask), s.actions, target=True)
            for s in chunks
        ]
        policy.set_training_mode(was_training)
        return features, weight

    # ------------------------------------------------------------------ running
    def learn(
        self: SelfEPR,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "EPR",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfEPR:
        """
        SB3's ``learn``; the bonus, if any, is optimistic (UCB: r + beta b). With a ``SubprocVecEnv``, a worker
        that dies raises a :class:`~sb3_epr.common.vec_env.SubprocWorkerError` naming its env index (instead of a
        hang), and the VecEnv is closed (see :func:`~sb3_epr.common.vec_env.watch_subproc_workers`).
        """
        self._offline_source.forget()  # the buffer now also holds collected transitions
        with self.bonus_state.mode_scope("optimistic"), watch_subproc_workers(self.env):
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )

    def _buffer_spec(self) -> offline.BufferSpec:
        """What a replay buffer of this model must fit (see :class:`~sb3_epr.epr.offline.BufferSpec`)."""
        assert isinstance(self.replay_buffer_class, type) and issubclass(self.replay_buffer_class, HistoryReplayBuffer)
        return offline.BufferSpec(
            self.observation_space,
            self.action_space,
            self.history_length,
            self.device,
            self.replay_buffer_class,
            dict(self.replay_buffer_kwargs or {}),
            self.policy.scale_action,
            None if self.env is None else self.n_envs,
            self.verbose,
        )

    def load_offline_dataset(self, dataset: Any) -> HistoryReplayBuffer:
        """
        Read and check an offline dataset and store it, vectorised, in a new history buffer of the model's kind
        (the model itself is not changed). ``learn_offline`` accepts the result.

        :param dataset: a Minari dataset (object or local id), the path of a buffer saved with
            ``save_replay_buffer``, or a dict / ``.npz`` path of arrays (Minari's layout, or D4RL's:
            ``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts``); see :mod:`sb3_epr.epr.offline`
        :return: the filled buffer
        """
        return offline.load_offline_buffer(dataset, self._buffer_spec())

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
        replace_buffer: bool = False,
    ) -> SelfEPR:
        """
        Train on a fixed dataset with the bonus subtracted (LCB, paper §3.1); the env is never stepped (only an
        EvalCallback you pass steps its own eval env).

        The dataset becomes the model's replay buffer. A replay buffer that already holds transitions (collected
        by ``learn()`` or loaded) is never replaced silently: this raises a ``ValueError`` unless
        ``replace_buffer=True`` (save it first with ``save_replay_buffer``). Calling ``learn_offline`` again with
        the same dataset (the same object or path), or with ``model.replay_buffer``, continues training on the
        stored buffer without reloading it.

        :param dataset: a dataset (see :meth:`load_offline_dataset`), or a :class:`HistoryReplayBuffer` returned by
            it (or ``model.replay_buffer``); it is checked before any training
        :param gradient_steps: number of gradient updates (``num_timesteps`` counts them; callbacks run after each)
        :param callback: callback(s) called after every update (e.g. EvalCallback; a ConfidenceBonusCallback of
            yours replaces the automatic one)
        :param log_interval: dump the logs every this many updates
        :param tb_log_name: the name of the run for TensorBoard logging
        :param reset_num_timesteps: whether or not to reset the current timestep number (used in logging)
        :param progress_bar: Display a progress bar using tqdm and rich.
        :param ood_penalty: with ``bonus_coef > 0``, also regress the critic heads on the policy's and uniform
            actions toward ``Q' - beta * b`` (see :func:`~sb3_epr.epr.offline.ood_penalty_step`); off by default
        :param replace_buffer: allow replacing a replay buffer that holds transitions
        :return: the trained model
        """
        if isinstance(gradient_steps, bool) or int(gradient_steps) < 1:
            raise ValueError(f"gradient_steps must be a positive integer, got {gradient_steps!r}")
        current = getattr(self, "replay_buffer", None)
        spec = self._buffer_spec()
        self.replay_buffer = offline.offline_buffer(dataset, current, self._offline_source, spec, replace_buffer)
        state = self.bonus_state
        with state.mode_scope("pessimistic"):
            total, callback = self._setup_learn(int(gradient_steps), callback, reset_num_timesteps, tb_log_name, progress_bar)
            callback.on_training_start(locals(), globals())
            while self.num_timesteps < total:
                self.train(gradient_steps=1, batch_size=self.batch_size)
                if ood_penalty and state.active_mode == "pessimistic":
                    assert state.elliptical_bonus is not None
                    data = self.sample_batch(self.batch_size)
                    bonus, trains_encoder = state.elliptical_bonus, self.critic_trains_encoder
                    loss = offline.ood_penalty_step(self.policy, data, bonus, state.beta, trains_encoder)
                    self.logger.record("train/ood_penalty_loss", loss.item())
                self.num_timesteps += 1
                self._update_current_progress_remaining(self.num_timesteps, total)
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval > 0 and self.num_timesteps % log_interval == 0:
                    self.logger.record("time/gradient_steps", self.num_timesteps)
                    self.logger.dump(step=self.num_timesteps)
            callback.on_training_end()
        return self

    # ------------------------------------------------------------------ saving
    def _excluded_save_params(self) -> list[str]:
        excluded = ["actor", "critic", "critic_target", "bonus_state", "_rollout_window", "_offline_source"]
        excluded += ["_compiled_update", "_compiled_adam", "_compiled_beta", "_finite_guard", "_once_warnings"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "policy.critic_optimizer", "policy.model_optimizer"]
        if self.bonus_state.elliptical_bonus is not None:
            state_dicts.append("bonus_state.elliptical_bonus")  # Sigma, its factor and its last refresh
        if self.ent_coef_optimizer is not None:
            saved_pytorch_variables = ["log_ent_coef"]
            state_dicts.append("ent_coef_optimizer")
        else:
            saved_pytorch_variables = ["ent_coef_tensor"]
        return state_dicts, saved_pytorch_variables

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
        atomic_write(path, "zip", lambda target: super(EPR, self).save(target, exclude=exclude, include=include))

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the replay buffer as a pickle file (see ``OffPolicyAlgorithm.save_replay_buffer``), atomically like
        :meth:`save`.

        :param path: where to save (``.pkl`` is added when the path has no suffix), or an open binary stream
        """
        atomic_write(path, "pkl", super().save_replay_buffer)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Load a replay buffer saved by ``save_replay_buffer``, after checking that it fits the model: a
        :class:`HistoryReplayBuffer` with the model's history length, spaces and number of envs. A buffer that
        does not fit raises a clear error and the model keeps its current buffer.

        :param path: the pickle file (``.pkl`` is added when the path has no suffix), or an open binary stream
        :param truncate_last_traj: unused (for HER in SB3; EPR ends the stored episodes when the env is reset)
        """
        buffer = load_from_pkl(path, self.verbose)
        offline.check_buffer_fits(buffer, self._buffer_spec(), online=True)
        buffer.device = self.device  # the saved device may not exist here (as SB3 does)
        self.replay_buffer = buffer

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        SB3's ``set_parameters``; parameters that hold Sigma give the model a Sigma if it has none (a model whose
        bonus was attached by a callback of yours saves one even with ``bonus_coef=0``).
        """
        if isinstance(load_path_or_dict, dict):
            params = dict(load_path_or_dict)
        else:
            _, loaded, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
            params = dict(loaded or {})
        if "_elliptical_bonus" in params:  # the name of Sigma in older model files
            params["bonus_state.elliptical_bonus"] = params.pop("_elliptical_bonus")
        if "bonus_state.elliptical_bonus" in params and self.bonus_state.elliptical_bonus is None:
            self.bonus_state.elliptical_bonus = EllipticalBonus(self.n_random_features, self.bonus_ridge, device=self.device)
        super().set_parameters(params, exact_match=exact_match, device=device)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfEPR],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        **kwargs: Any,
    ) -> SelfEPR:
        """
        Load an EPR model from a zip file (see ``BaseAlgorithm.load``, whose other arguments it takes); a file that is
        not an EPR model raises a ``ValueError`` naming the problem before anything is rebuilt.
        """
        saved = check_epr_file(path)
        absent = {name: value for name, value in _ABSENT_ATTRIBUTE_VALUES.items() if name not in saved}
        return super().load(path, env=env, device=device, **{**copy.deepcopy(absent), **kwargs})
