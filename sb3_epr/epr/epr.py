"""
EPR: Energy-based Predictive Representations, as an SB3 off-policy algorithm.

:meth:`EPR.train` is Algorithm 1 (steps 4-7); each gradient step (:meth:`EPR.gradient_step`, which
``compile_update`` compiles whole, see :mod:`sb3_epr.common.compiled_update`) runs these named steps, in this order:

1. :meth:`EPR.representation_loss`: f~ = f(x_t, a_t)/||f|| from the online f, g(o_{t+1}) and the negatives
   g(o_i) -> eq. 18 (:func:`sb3_epr.epr.policies.representation_loss`);
2. :meth:`EPR.entropy_step`: SAC's entropy coefficient alpha_ent;
3. :meth:`EPR.td_target`: ``y = r + gamma (1 - done) (min_j Q'_j(phi'(x_{t+1}, a')) - alpha_ent log pi(a' | x_{t+1}))``
   (:func:`soft_td_target`), a' ~ pi(. | x_{t+1}), phi' from the target f, Q' the target heads. The bonus mode
   changes it: ``learn()`` is optimistic (UCB, the reward is r + beta b(x_t, a_t)), ``learn_offline()`` pessimistic
   (LCB in PEVI's form, Jin et al. 2021: Q^ = Q - beta b(x, a) at every action read, here ``min_j Q'_j - beta b``);
4. :func:`soft_q_loss` on phi(f~(x_t, a_t)) (the online f, "joint", ``critic_trains_encoder=True``; or the
   target f with gradients stopped), then :meth:`EPR.representation_and_critic_step` on eq. 18 + the TD loss;
5. :meth:`EPR.actor_loss`: ``alpha_ent log pi(a | x_t) - Q^(x_t, a)`` (:func:`soft_actor_loss`), a ~ pi(. | x_t),
   Q^ = min_j Q_j, minus beta b(x_t, a) under the LCB, then :meth:`EPR.actor_step`;
6. :meth:`EPR.polyak_updates` of the critic heads (``tau``) and of f (``model_tau``).
"""

import errno
import io
import json
import os
import pathlib
import re
import stat
import uuid
import warnings
import zipfile
import zlib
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
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.sac.policies import Actor
from stable_baselines3.common.utils import FloatSchedule, polyak_update, update_learning_rate
from torch import nn
from torch.nn import functional as F

from sb3_epr.common.bonus import BONUS_DEFAULTS, BonusMode, BonusSettings, ConfidenceBonusCallback, EllipticalBonus
from sb3_epr.common.compiled_update import (
    CompiledAdam,
    CompiledUpdate,
    compile_kwargs,
    lerp_polyak,
)
from sb3_epr.common.buffers import (
    DictHistoryReplayBuffer,
    HistoryReplayBuffer,
    HistoryReplayBufferSamples,
    check_env_values,
)
from sb3_epr.common.history import HistoryState, HistoryWindow
from sb3_epr.common.vec_env import watch_subproc_workers
from sb3_epr.epr.policies import (
    CnnPolicy,
    EPRPolicy,
    MlpPolicy,
    MultiInputPolicy,
    RandomFeatureCritic,
    energy_terms,
    representation_loss,
)
from sb3_epr.epr import diagnostics
from sb3_epr.epr.offline import check_buffer_fits, load_offline_buffer

SelfEPR = TypeVar("SelfEPR", bound="EPR")


def soft_td_target(
    rewards: th.Tensor,
    dones: th.Tensor,
    next_q: th.Tensor,
    next_log_prob: th.Tensor,
    ent_coef: th.Tensor,
    gamma: float,
) -> th.Tensor:
    """
    SAC's soft TD target ``y = r + gamma (1 - done) (Q'(x', a') - alpha_ent log pi(a' | x'))``.

    :param rewards: r (with the UCB bonus already added), ``(B, 1)``
    :param dones: 1 where the episode terminated, ``(B, 1)``
    :param next_q: min_j Q'_j(x', a') (minus beta b(x', a') under the LCB), ``(B, 1)``
    :param next_log_prob: log pi(a' | x'), ``(B, 1)``
    :param ent_coef: alpha_ent
    :param gamma: the discount factor
    :return: y, ``(B, 1)``
    """
    for name, value in (("rewards", rewards), ("dones", dones), ("next_q", next_q), ("next_log_prob", next_log_prob)):
        if value.dim() != 2 or value.shape[1] != 1 or value.shape[0] != rewards.shape[0]:
            raise ValueError(f"{name} must have shape (B, 1) = ({rewards.shape[0]}, 1), got {tuple(value.shape)}")
    return rewards + (1 - dones) * gamma * (next_q - ent_coef * next_log_prob)


def scale_gradient(tensor: th.Tensor, scale: float) -> th.Tensor:
    """
    ``tensor`` in the forward pass (exactly), with its gradient multiplied by ``scale`` in the backward pass:
    ``stop_gradient(x) + scale * (x - stop_gradient(x))``; ``scale == 1`` returns ``tensor`` itself.
    """
    if scale == 1.0:
        return tensor
    detached = tensor.detach()
    return detached + scale * (tensor - detached)


def soft_q_loss(current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
    """
    The critic loss of SAC summed over the heads: ``1/2 sum_j mean_b (Q_j(x_b, a_b) - y_b)^2``.

    :param current_q: Q_j of every head, ``(B, n_critics)``
    :param target_q: y, ``(B, 1)``
    """
    if current_q.dim() != 2 or target_q.shape != (current_q.shape[0], 1):
        raise ValueError(f"current_q must be (B, n_critics) and target_q (B, 1), got {tuple(current_q.shape)}, "
                         f"{tuple(target_q.shape)}")
    return 0.5 * F.mse_loss(current_q, target_q.expand_as(current_q), reduction="none").mean(0).sum()


def soft_actor_loss(log_prob: th.Tensor, q_pi: th.Tensor, ent_coef: th.Tensor) -> th.Tensor:
    """
    SAC's actor loss ``mean(alpha_ent log pi(a | x) - Q^(x, a))``, a ~ pi(. | x).

    :param log_prob: log pi(a | x), ``(B, 1)``
    :param q_pi: Q^(x, a), ``(B, 1)``
    :param ent_coef: alpha_ent
    """
    if log_prob.shape != q_pi.shape or log_prob.dim() != 2 or log_prob.shape[1] != 1:
        raise ValueError(f"log_prob and q_pi must both be (B, 1), got {tuple(log_prob.shape)}, {tuple(q_pi.shape)}")
    return (ent_coef * log_prob - q_pi).mean()


class _TrainLogs:
    """The values one train() call logs, kept as tensors and read once at its end (no host sync per step)."""

    names: ClassVar[tuple[str, ...]] = ("representation_loss", "critic_loss", "actor_loss", "ent_coef", "ent_coef_loss")

    def __init__(self) -> None:
        self.values: dict[str, list[th.Tensor]] = {name: [] for name in self.names}
        self.bonuses: list[th.Tensor] = []

    def add(self, name: str, value: th.Tensor) -> None:
        self.values[name].append(value)

    def add_bonus(self, bonus: th.Tensor) -> None:
        self.bonuses.append(bonus.detach().reshape(-1))

    def cloned(self) -> "_TrainLogs":
        """A copy with copied tensors (a CUDA-graph replay overwrites the previous replay's outputs)."""
        copy = _TrainLogs()
        copy.values = {name: [value.clone() for value in values] for name, values in self.values.items()}
        copy.bonuses = [bonus.clone() for bonus in self.bonuses]
        return copy

    def extend(self, other: "_TrainLogs") -> None:
        """Append the values of ``other`` (one gradient step's) to these."""
        for name, values in other.values.items():
            self.values[name].extend(values)
        self.bonuses.extend(other.bonuses)

    def record(self, logger: Any) -> None:
        for name, values in self.values.items():
            if values:
                logger.record(f"train/{name}", th.stack(values).mean().item())
        if self.bonuses:
            bonuses = th.cat(self.bonuses)
            logger.record("train/bonus_mean", bonuses.mean().item())
            logger.record("train/bonus_max", bonuses.max().item())


class _LastFiniteState:
    """
    A copy of the tensors that a ``train()`` call changes (parameters, buffers, optimizer states), taken before the
    call, so that the call can be undone in place when it turns them non-finite (the compiled step keeps working
    on the same tensors). It holds one preallocated copy, refreshed with one ``_foreach_copy_`` per call.

    :param tensors: the tensors to keep (parameters, buffers, ``log_ent_coef``)
    :param optimizers: the optimizers whose state to keep (a state created during the call is dropped on restore)
    """

    def __init__(self, tensors: list[th.Tensor], optimizers: list[th.optim.Optimizer]):
        self.optimizers = optimizers
        self.sources: list[th.Tensor] = []
        self.copies: list[th.Tensor] = []
        self.n_checked = 0
        self.known_states: list[set[int]] = []
        self.capture(tensors)

    def capture(self, tensors: list[th.Tensor]) -> None:
        """Copy ``tensors`` and the optimizers' current states (reusing the copies of the previous capture)."""
        self.known_states = [{id(param) for param in optimizer.state} for optimizer in self.optimizers]
        states = [
            value
            for optimizer in self.optimizers
            for state in optimizer.state.values()
            for value in state.values()
            if isinstance(value, th.Tensor)
        ]
        sources = [tensor.detach() for tensor in [*tensors, *states]]
        self.n_checked = len(tensors)  # Adam's states turn non-finite only with the parameters: these are checked
        same = len(sources) == len(self.sources) and all(a is b for a, b in zip(sources, self.sources, strict=True))
        if not same:
            self.sources = sources
            self.copies = [source.clone() for source in sources]
            return
        with th.no_grad():
            th._foreach_copy_(self.copies, self.sources)

    def all_finite(self, extra: list[th.Tensor]) -> bool:
        """Whether ``extra`` (e.g. the losses) and the kept floating tensors are finite: one host read."""
        floating = [source for source in self.sources[: self.n_checked] if source.is_floating_point()]
        norms = [th.stack(th._foreach_norm(floating))] if floating else []
        values = [value.detach().reshape(-1).float() for value in [*extra, *norms]]
        return bool(th.isfinite(th.cat(values)).all()) if values else True

    def restore(self) -> None:
        """Put the copied values back in place, and drop the optimizer states created since the capture."""
        with th.no_grad():
            th._foreach_copy_(self.sources, self.copies)
        for optimizer, known in zip(self.optimizers, self.known_states, strict=True):
            for param in [param for param in optimizer.state if id(param) not in known]:
                del optimizer.state[param]


class _Identity:
    """A dataset object remembered by identity (learn_offline() reuses its buffer when it is passed again)."""

    def __init__(self, obj: Any):
        self.obj = obj


def _same_source(dataset: Any, source: Any) -> bool:
    if isinstance(source, _Identity):
        return source.obj is dataset
    if isinstance(dataset, str | pathlib.Path):
        return pathlib.Path(dataset).resolve() == pathlib.Path(source).resolve()
    return False


@contextmanager
def _frozen(*modules: nn.Module) -> Iterator[None]:
    """
    Stop parameter gradients of ``modules`` (inputs still get gradients), e.g. for the actor loss. Inside the
    compiled step it does nothing: there the optimizer steps take the gradients of their own parameters only.
    """
    if th.compiler.is_compiling():
        yield
        return
    params = [p for module in modules for p in module.parameters() if p.requires_grad]
    for param in params:
        param.requires_grad_(False)
    try:
        yield
    finally:
        for param in params:
            param.requires_grad_(True)


def _temporary_name(final: pathlib.Path) -> str:
    """The name of a temporary file for ``final``: hidden, with the writer's pid (to tell stale ones apart)."""
    return f".{final.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"


def _remove_stale_temporaries(final: pathlib.Path) -> None:
    """
    Remove the temporary files that earlier saves of ``final`` left behind when they were killed: those of a
    process that no longer runs (or of an older naming without a pid). A save in progress elsewhere is left alone.
    """
    pattern = re.compile(rf"^\.{re.escape(final.name)}\.(?:(\d+)\.)?[0-9a-f]{{32}}\.tmp$")
    try:
        candidates = list(final.parent.iterdir())
    except OSError:
        return
    for candidate in candidates:
        match = pattern.match(candidate.name)
        if match is None:
            continue
        pid = int(match.group(1)) if match.group(1) else None
        if pid is not None and pid != os.getpid():
            try:
                os.kill(pid, 0)
                continue  # its writer still runs
            except ProcessLookupError:
                pass
            except PermissionError:
                continue  # a running process of another user
        elif pid == os.getpid():
            continue  # another save of this process, in progress (a thread)
        candidate.unlink(missing_ok=True)


def _atomic_write(
    path: str | pathlib.Path | io.BufferedIOBase, suffix: str, write: Callable[[pathlib.Path | io.BufferedIOBase], None]
) -> None:
    """
    Run ``write`` on a temporary file next to ``path`` (SB3's naming: ``.<suffix>`` added when the path has none),
    flush it to disk, then ``os.replace`` it onto the final path. On any error the temporary file is removed and the
    file at ``path``, if any, is left as it was. Streams are written directly.

    As SB3's plain write would: a symbolic link at ``path`` is written through (its target is replaced), and a file
    that this process may not write raises a ``PermissionError``. Temporary files left by killed saves of the same
    path are removed.
    """
    if not isinstance(path, str | pathlib.Path):
        write(path)
        return
    if str(path) == "":
        raise ValueError(f"path must name a file to save to (e.g. 'model.zip'), got {path!r}")
    final = pathlib.Path(path)
    if final.suffix == "":
        final = final.with_name(f"{final.name}.{suffix}")
    if final.is_symlink():
        final = pathlib.Path(os.path.realpath(final))  # write through the link, as open() would
    if final.is_dir():
        raise IsADirectoryError(f"Cannot save to {final}: it is a folder")
    if final.exists() and not os.access(final, os.W_OK):
        raise PermissionError(errno.EACCES, f"Cannot save to {final}: the file is not writable (as SB3's save)", str(final))
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(final)
    temporary = final.with_name(_temporary_name(final))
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


# The files of an EPR archive besides "data" (saved by _get_torch_save_params), and the integer fields of "data"
_REQUIRED_ARCHIVE_FILES = ("policy.pth", "actor.optimizer.pth", "policy.critic_optimizer.pth", "policy.model_optimizer.pth")
_INTEGER_FIELDS = ("history_length", "embedding_dim", "n_random_features", "n_extra_negatives", "representation_updates")


def _read_archive(archive: zipfile.ZipFile, what: Any) -> dict[str, Any]:
    """The ``data`` of an SB3 archive, after checking every member's CRC (a damaged file is named)."""
    damaged = archive.testzip()
    if damaged is not None:
        raise ValueError(f"{what} is damaged: its member {damaged!r} fails its CRC check (the file was corrupted)")
    data = json.loads(archive.read("data"))
    if not isinstance(data, dict):
        raise ValueError(f"{what}: its 'data' member is not a JSON object")
    data["__archive_files__"] = archive.namelist()
    return data


def _check_epr_file(path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Raise a clear error if ``path`` is not a model saved by EPR (before SB3 tries to rebuild it)."""
    what = path if isinstance(path, str | pathlib.Path) else "the given stream"
    try:
        if isinstance(path, str | pathlib.Path):
            if str(path) == "":
                raise ValueError(f"path must name a saved model (e.g. 'model.zip'), got {path!r}")
            candidate = pathlib.Path(path)
            if not candidate.exists() and candidate.with_suffix(".zip").exists():
                candidate = candidate.with_suffix(".zip")
            if not candidate.exists():
                raise FileNotFoundError(f"No EPR model at {path} (nor {path}.zip)")
            with zipfile.ZipFile(candidate) as archive:
                data = _read_archive(archive, what)
        else:
            start = path.tell()
            with zipfile.ZipFile(path) as archive:  # type: ignore[arg-type]
                data = _read_archive(archive, what)
            path.seek(start)
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError, zlib.error, EOFError) as error:
        raise ValueError(f"{what} is not a model saved by EPR.save() (not an SB3 zip archive: {error})") from error
    missing_fields = [name for name in ("history_length", "n_random_features", "embedding_dim") if name not in data]
    if missing_fields:  # EPR's own attributes, saved by every EPR model (whatever its EPRPolicy subclass)
        raise ValueError(
            f"{what} is an SB3 archive but not an EPR model: its data has no {', '.join(missing_fields)} (its policy "
            f"comes from {_policy_module(data)!r}). Load it with the algorithm class that saved it."
        )
    for field in _INTEGER_FIELDS:
        if field in data and (isinstance(data[field], bool) or not isinstance(data[field], int)):
            raise ValueError(f"{what}: the field {field!r} of its 'data' must be an integer, got {data[field]!r}")
    missing = [name for name in _REQUIRED_ARCHIVE_FILES if name not in data["__archive_files__"]]
    if missing:
        raise ValueError(
            f"{what} lacks {missing} (the parameters and optimizer states of the policy): it is incomplete"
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
    :param compile_update: False (default): the eager gradient step. True, or a dict of ``torch.compile``
        arguments (merged over ``fullgraph=True, dynamic=False``; e.g. ``dict(mode="reduce-overhead")`` for CUDA
        graphs on a GPU): the whole gradient step (:meth:`gradient_step`) is compiled into one graph, with the same
        numbers as eager within float round-off. Compiling costs time once per process (see the docs for when it
        pays); it is saved with the model, and where the compiler does not work the step runs eagerly, with a warning
    :param diagnostics_interval: with ``verbose >= 1``, log :meth:`diagnose` (contrastive accuracy, eq. 18's terms,
        phi's effective rank, the gradient norms into f, the twin heads' gap) as ``train/`` keys every this many
        gradient steps, on the last batch (0: never). It is read-only and leaves training unchanged
    :param critic_encoder_grad_scale: with ``critic_trains_encoder=True``, the factor in (0, 1] on the gradient
        that the TD loss sends into f (1: the full joint gradient; the forward pass is unchanged). Eq. 18's
        gradient is not scaled; a small factor keeps f mostly predictive when the TD gradient would dominate it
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
    diagnostics_interval: int = 500  # also the value of models saved before the argument existed
    critic_encoder_grad_scale: float = 1.0  # idem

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
        bonus_coef: float = BONUS_DEFAULTS.coef,
        bonus_ridge: float = BONUS_DEFAULTS.ridge,
        bonus_refresh_interval: int = BONUS_DEFAULTS.refresh_interval,
        bonus_sigma_mode: str = BONUS_DEFAULTS.sigma_mode,
        bonus_decay: float = BONUS_DEFAULTS.decay,
        bonus_rebuild_samples: int = BONUS_DEFAULTS.rebuild_samples,
        bonus_schedule: str = "constant",
        compile_update: bool | dict[str, Any] = False,
        diagnostics_interval: int = 500,
        critic_encoder_grad_scale: float = 1.0,
    ):
        # Checks every bonus argument before anything is built
        BonusSettings(
            bonus_coef, bonus_ridge, bonus_refresh_interval, bonus_sigma_mode, bonus_decay, bonus_rebuild_samples,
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
            gamma=gamma,
            energy_lambda=energy_lambda,
            learning_rate=learning_rate,
            model_learning_rate=model_learning_rate,
            ent_coef=ent_coef,
            target_entropy=target_entropy,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            learning_starts=learning_starts,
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
        # The bonus: Sigma (saved with the model), beta and the mode that gives its sign (see common.bonus)
        self._elliptical_bonus: EllipticalBonus | None = None
        self._has_elliptical_bonus = float(bonus_coef) != 0.0
        self._bonus_mode: BonusMode = "none"
        self._bonus_attached = False
        self._bonus_beta = 0.0
        self._offline_source: Any = None  # the dataset that learn_offline() loaded into the replay buffer
        self.bonus_coef = float(bonus_coef)
        self.bonus_ridge = float(bonus_ridge)
        self.bonus_refresh_interval = int(bonus_refresh_interval)
        self.bonus_sigma_mode = bonus_sigma_mode
        self.bonus_decay = float(bonus_decay)
        self.bonus_rebuild_samples = int(bonus_rebuild_samples)
        self.bonus_schedule = bonus_schedule
        if compile_kwargs(compile_update) is not None and use_sde:
            # gSDE keeps its noise matrix, with its autograd graph, on the actor between calls: the compiler
            # cannot take gradients through a graph made outside the compiled step
            raise ValueError("compile_update does not support use_sde=True (gSDE); use the eager step")
        self.compile_update = compile_update
        self._compiled_update: CompiledUpdate | None = None  # built at the first train() call
        self._last_finite_state: _LastFiniteState | None = None  # the state before the current train() call
        is_int = isinstance(diagnostics_interval, int | np.integer) and not isinstance(diagnostics_interval, bool)
        if not is_int or diagnostics_interval < 0:
            raise ValueError(f"diagnostics_interval must be an integer >= 0 (0: no diagnostics), got {diagnostics_interval!r}")
        self.diagnostics_interval = int(diagnostics_interval)
        scale = critic_encoder_grad_scale
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0.0 < float(scale) <= 1.0:
            raise ValueError(f"critic_encoder_grad_scale must be a number in (0, 1], got {scale!r}")
        self.critic_encoder_grad_scale = float(scale)

        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ checks
    @staticmethod
    def _check_arguments(**values: Any) -> None:  # noqa: C901
        """Refuse, naming the argument and the expected range, what would fail later or train into NaN."""

        def is_int(value: Any) -> bool:
            return not isinstance(value, bool) and isinstance(value, int | np.integer)

        def is_number(value: Any) -> bool:
            return not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)

        positive_ints = ("history_length", "embedding_dim", "n_random_features", "buffer_size", "batch_size")
        for name in positive_ints:
            value = values[name]
            if not is_int(value) or value < 1:
                extra = " (1 is the MDP case)" if name == "history_length" else ""
                raise ValueError(f"{name} must be a positive integer{extra}, got {value!r}")
        if int(values["representation_updates"]) < 1:
            raise ValueError(f"representation_updates must be >= 1, got {values['representation_updates']!r}")
        if int(values["n_extra_negatives"]) < 0:
            raise ValueError(f"n_extra_negatives must be >= 0, got {values['n_extra_negatives']!r}")
        if int(values["target_update_interval"]) < 1:
            raise ValueError(f"target_update_interval must be >= 1, got {values['target_update_interval']!r}")
        if not is_int(values["learning_starts"]) or values["learning_starts"] < 0:
            raise ValueError(f"learning_starts must be an integer >= 0, got {values['learning_starts']!r}")
        if not is_int(values["gradient_steps"]) or values["gradient_steps"] < -1:
            raise ValueError(
                f"gradient_steps must be an integer >= 0, or -1 (as many as env steps collected), got "
                f"{values['gradient_steps']!r}"
            )
        train_freq = values["train_freq"]
        frequency, unit = train_freq if isinstance(train_freq, tuple) and len(train_freq) == 2 else (train_freq, "step")
        if not is_int(frequency) or frequency < 1 or unit not in ("step", "episode"):
            raise ValueError(
                f"train_freq must be a positive integer or a tuple (positive integer, 'step' or 'episode'), got "
                f"{train_freq!r}"
            )
        finite = ("normalization_coef", "energy_lambda", "gamma", "tau", "model_tau", "random_action_prob")
        for name in finite:
            if not is_number(values[name]) or not np.isfinite(values[name]):
                raise ValueError(f"{name} must be a finite number, got {values[name]!r}")
        if values["normalization_coef"] < 0:
            raise ValueError(f"normalization_coef (alpha) must be >= 0, got {values['normalization_coef']!r}")
        if not 0.0 <= values["gamma"] <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {values['gamma']!r}")
        if not 0.0 <= values["tau"] <= 1.0:
            raise ValueError(f"tau must be in [0, 1] (0: the target critic heads never move), got {values['tau']!r}")
        if not 0.0 < values["model_tau"] <= 1.0:
            raise ValueError(f"model_tau must be in (0, 1], got {values['model_tau']!r}")
        if not 0.0 <= values["random_action_prob"] <= 1.0:
            raise ValueError(f"random_action_prob must be in [0, 1], got {values['random_action_prob']!r}")
        for name in ("learning_rate", "model_learning_rate"):
            value = values[name]
            if not callable(value) and (not is_number(value) or not np.isfinite(value) or value < 0):
                raise ValueError(f"{name} must be a finite number >= 0 or a schedule (a callable), got {value!r}")
        EPR._check_ent_coef(values["ent_coef"], values["target_entropy"])

    @staticmethod
    def _check_ent_coef(ent_coef: Any, target_entropy: Any) -> None:
        """``ent_coef``: ``"auto"``, ``"auto_<init>"`` with init > 0, or a finite number >= 0; ``target_entropy``:
        ``"auto"`` or a finite number."""
        expected = "'auto', 'auto_<initial value > 0>' (e.g. 'auto_0.1') or a finite number >= 0"
        if isinstance(ent_coef, str):
            init = ent_coef[len("auto_") :] if ent_coef.startswith("auto_") else None
            if ent_coef != "auto" and init is None:
                raise ValueError(f"ent_coef must be {expected}, got {ent_coef!r}")
            if init is not None:
                try:
                    value = float(init)
                except ValueError:
                    value = float("nan")
                if not np.isfinite(value) or value <= 0:
                    raise ValueError(f"ent_coef must be {expected}, got {ent_coef!r}")
        elif isinstance(ent_coef, bool) or not isinstance(ent_coef, int | float | np.integer | np.floating) or not (
            np.isfinite(ent_coef) and ent_coef >= 0
        ):
            raise ValueError(f"ent_coef must be {expected}, got {ent_coef!r}")
        if not (target_entropy == "auto" or (
            not isinstance(target_entropy, bool | str)
            and isinstance(target_entropy, int | float | np.integer | np.floating)
            and np.isfinite(target_entropy)
        )):
            raise ValueError(f"target_entropy must be 'auto' or a finite number, got {target_entropy!r}")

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
        if self.policy_kwargs.get("encoder_per_head") and getattr(self, "_has_elliptical_bonus", False):
            raise ValueError(
                "policy_kwargs encoder_per_head=True does not work with the elliptical bonus (bonus_coef > 0): Sigma "
                "is built on one phi; use bonus_coef=0 or the shared f"
            )
        # The policy is built with the user's policy_kwargs plus the algorithm-level ones; self.policy_kwargs keeps
        # (and saves) only the user's, so that load(path, policy_kwargs=...) accepts the kwargs the model was made with
        user_policy_kwargs = self.policy_kwargs
        self.policy_kwargs = {**user_policy_kwargs, **self._algorithm_policy_kwargs(user_policy_kwargs)}
        try:
            super()._setup_model()
        finally:
            self.policy_kwargs = user_policy_kwargs
        self._create_aliases()
        if getattr(self, "_has_elliptical_bonus", False):
            # Sigma = lambda_b I until a ConfidenceBonusCallback builds it (or load() fills in the saved one)
            self._elliptical_bonus = EllipticalBonus(self.n_random_features, self.bonus_ridge, device=self.device)
        self.model_lr_schedule = FloatSchedule(self.model_learning_rate)
        self._compiled_update = None  # rebuilt on the new modules at the next train() call
        self._last_finite_state = None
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
        extra: dict[str, Any] = {
            "history_length": self.history_length,
            "embedding_dim": self.embedding_dim,
            "n_random_features": self.n_random_features,
            "energy_lambda": self.energy_lambda,
            "critic_trains_encoder": self.critic_trains_encoder,
            "model_learning_rate": self.model_learning_rate,
        }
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
            self._check_observations(self._last_obs, "reset observation")  # type: ignore[arg-type]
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
            self._check_observations(new_obs, "reset observation", np.asarray(dones, dtype=bool))
        self._warn_if_large_rewards(reward)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        assert self._rollout_window is not None
        # The window moves on with the executed action; it restarts where an episode ended (new_obs is then
        # the first observation of the next episode, VecEnv resets automatically)
        self._rollout_window.push(buffer_action, new_obs, dones)

    @staticmethod
    def _check_observations(obs: np.ndarray | dict[str, np.ndarray], what: str, envs: np.ndarray | None = None) -> None:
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

    # Rewards beyond this magnitude are warned about once per model (the critic's loss grows as their square)
    large_reward_threshold: ClassVar[float] = 1e6
    _warned_large_rewards: bool = False

    def _warn_if_large_rewards(self, reward: np.ndarray) -> None:
        """Warn once per model when a reward (as the critic sees it) exceeds :attr:`large_reward_threshold`."""
        if self._warned_large_rewards or not np.size(reward):
            return
        largest = float(np.max(np.abs(np.asarray(reward, dtype=np.float64))))
        if largest > self.large_reward_threshold:
            self._warned_large_rewards = True
            warnings.warn(
                f"A reward of magnitude {largest:.3g} reached EPR (more than {self.large_reward_threshold:.0e}): the "
                "critic's TD loss grows as its square, and training is likely to be slow or unstable. Scale the "
                "rewards, e.g. with stable_baselines3.common.vec_env.VecNormalize(env, norm_reward=True) "
                "(this warning is shown once per model).",
                UserWarning,
                stacklevel=2,
            )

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

    # ------------------------------------------------------------------ learning: Algorithm 1, steps 4-7
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """``gradient_steps`` gradient steps of Algorithm 1 (steps 4-7), each on a fresh batch of windows."""
        self.policy.set_training_mode(True)
        self._update_learning_rates()
        mode, beta = self.active_bonus_mode, self._bonus_beta
        step: Any = self.gradient_step
        beta_arg: float | th.Tensor = beta
        if compile_kwargs(self.compile_update) is not None:
            step, beta_arg = self._compiled_step(), self._compiled_beta.fill_(beta)
        self._keep_finite_state()
        logs = _TrainLogs()
        gradient_step = 0
        try:
            for gradient_step in range(gradient_steps):
                for _ in range(self.representation_updates - 1):  # extra (f, g) updates on eq. 18 (eager)
                    logs.add("representation_loss", self.representation_step(self.sample_batch(self.batch_size)))
                data = self.sample_batch(batch_size)
                extra = self.sample_extra_negatives()
                update_heads = gradient_step % self.target_update_interval == 0
                logs.extend(step(data, extra, update_heads, mode, beta_arg))
        except ValueError as error:  # torch's distributions refuse NaN parameters before any loss exists
            self._stop_if_non_finite(error, gradient_step)
            raise
        self._check_finite_updates(logs, gradient_steps)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        logs.record(self.logger)
        interval = self.diagnostics_interval
        if self.verbose >= 1 and interval > 0 and self._n_updates // interval > (self._n_updates - gradient_steps) // interval:
            for name, value in self.diagnose(data).items():
                self.logger.record(f"train/{name}", value)

    def diagnose(self, data: HistoryReplayBufferSamples | None = None) -> dict[str, float]:
        """
        Read-only diagnostics of the representation and the critic on a batch (no parameter moves; the random
        generators are restored, see :mod:`sb3_epr.epr.diagnostics`):

        - ``contrastive_accuracy``: the share of rows whose own o_{t+1} has the highest energy f~^T g among eq. 18's
          negatives (chance is 1/m);
        - ``energy_positive`` and ``energy_log_partition_sq``: eq. 18's two terms apart, the mean positive energy
          f~^T g(o_{t+1}) + lambda and the mean squared log partition (before its weight alpha);
        - ``phi_effective_rank``: :func:`~sb3_epr.epr.diagnostics.effective_rank` of the batch's phi(x_t, a_t)
          (its positive mean direction dominates it), ``phi_effective_rank_centered`` the same of phi minus its batch
          mean, and ``f_effective_rank`` that of f~;
        - ``f_grad_norm_td`` and ``f_grad_norm_representation``: the norms of the gradients that the TD loss and
          eq. 18 send into f (the TD one after ``critic_encoder_grad_scale``, and 0 when
          ``critic_trains_encoder=False``);
        - ``q_mean``, ``q_target_mean`` and ``q_head_gap``: the mean Q(x_t, a_t) of the heads, the mean TD target (no
          bonus) and the mean |Q_1 - Q_2| between the first two heads (how much clipped double Q clips);
        - ``ent_coef``: SAC's entropy coefficient alpha_ent.

        :param data: the batch (default: a fresh one of ``batch_size`` from the buffer)
        :return: name -> value
        """
        policy = self.policy
        with diagnostics.preserved_rng(self.device):
            if data is None:
                data = self.sample_batch(self.batch_size)
            history = policy.history_features(data.observations, data.history_actions, data.history_mask)
            with th.no_grad():
                next_history = policy.history_features(
                    data.next_observations, data.next_history_actions, data.next_history_mask
                )
            f_normalized = policy.embed_history(history, data.actions)
            g_positive, g_negatives = self.next_observation_embeddings(data.next_observations)
            positive, log_partition, energies = energy_terms(f_normalized, g_positive, g_negatives, self.energy_lambda)
            loss = representation_loss(f_normalized, g_positive, g_negatives, self.energy_lambda, self.normalization_coef)
            ent_coef = self.ent_coef_tensor if self.log_ent_coef is None else th.exp(self.log_ent_coef.detach())
            target_q = self.td_target(data, next_history, ent_coef, None, "none", 0.0)
            phi = policy.phi(scale_gradient(f_normalized, self.critic_encoder_grad_scale))
            q = self.critic(phi)
            f_parameters = list(policy.history_encoder.parameters())
            rows = th.arange(len(energies), device=self.device)  # row i's own o_{t+1} is negative i
            if energies.dim() == 3:  # an f per head: accuracy over every head, ranks of the first head's
                rows = rows.unsqueeze(1)
                phi, f_normalized = phi[:, 0], f_normalized[:, 0]
            values = {
                "contrastive_accuracy": float((energies.argmax(dim=-1) == rows).float().mean()),
                "energy_positive": float(positive.detach().mean()),
                "energy_log_partition_sq": float(log_partition.detach().pow(2).mean()),
                "phi_effective_rank": diagnostics.effective_rank(phi),
                "phi_effective_rank_centered": diagnostics.effective_rank(phi - phi.mean(dim=0, keepdim=True)),
                "f_effective_rank": diagnostics.effective_rank(f_normalized),
                "f_grad_norm_representation": diagnostics.gradient_norm(loss, f_parameters, retain_graph=True),
                "f_grad_norm_td": 0.0,
                "q_mean": float(q.detach().mean()),
                "q_target_mean": float(target_q.mean()),
                "q_head_gap": float((q[:, 0] - q[:, 1]).detach().abs().mean()) if q.shape[1] > 1 else 0.0,
                "ent_coef": float(ent_coef.reshape(-1)[0]),
            }
            if self.critic_trains_encoder:
                values["f_grad_norm_td"] = diagnostics.gradient_norm(soft_q_loss(q, target_q), f_parameters)
        return values

    def _state_tensors(self) -> tuple[list[th.Tensor], list[th.optim.Optimizer]]:
        """The tensors and optimizers that a train() call changes."""
        tensors = [*self.policy.parameters(), *self.policy.buffers()]
        if self.log_ent_coef is not None:
            tensors.append(self.log_ent_coef)
        if self._elliptical_bonus is not None:
            tensors.extend(self._elliptical_bonus.buffers())
        optimizers = [self.policy.model_optimizer, self.policy.critic_optimizer, self.actor.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        return tensors, optimizers

    def _keep_finite_state(self) -> None:
        """Copy the state that the coming train() call changes, to restore it if the call turns it non-finite."""
        tensors, optimizers = self._state_tensors()
        keeper = self._last_finite_state
        if keeper is None or keeper.optimizers != optimizers:
            self._last_finite_state = _LastFiniteState(tensors, optimizers)
        else:
            keeper.capture(tensors)

    def _check_finite_updates(self, logs: _TrainLogs, gradient_steps: int) -> None:
        """
        After the updates of a train() call: if a loss or a parameter is NaN or inf, restore the parameters (and
        optimizer states) of before the call, the last finite ones, and raise a ``FloatingPointError`` naming the
        loss and the update. One host read per call.

        :param logs: the call's logged losses
        :param gradient_steps: the number of updates of the call
        """
        keeper = self._last_finite_state
        assert keeper is not None
        losses = [value for values in logs.values.values() for value in values]
        if keeper.all_finite(losses):
            return
        keeper.restore()
        first, last = self._n_updates + 1, self._n_updates + gradient_steps
        culprit = f"the parameters became non-finite in updates {first} to {last}"
        for name, values in logs.values.items():
            bad = [index for index, value in enumerate(values) if not bool(th.isfinite(value).all())]
            if bad:
                per_update = max(len(values) // max(gradient_steps, 1), 1)
                update = first + bad[0] // per_update
                culprit = f"train/{name} became {float(values[bad[0]].reshape(-1)[0])} at update {update}"
                break
        raise FloatingPointError(
            f"EPR stopped: {culprit}. The parameters and optimizer states were restored to their values after "
            f"update {first - 1}, the last finite ones (save() writes those). Common causes: observations or "
            "rewards of a huge magnitude (normalize them, e.g. with VecNormalize), or too large learning rates."
        )

    def _stop_if_non_finite(self, error: ValueError, gradient_step: int) -> None:
        """
        A ``ValueError`` raised inside a train() call: if it comes from NaN or inf (torch's check of the actor's
        distribution, or parameters that are no longer finite), restore the state of before the call and raise a
        ``FloatingPointError`` naming the update; otherwise return (the caller re-raises the error).

        :param error: the error
        :param gradient_step: the index of the failing update inside the call
        """
        keeper = self._last_finite_state
        assert keeper is not None
        if "invalid values" not in str(error) and keeper.all_finite([]):
            return
        keeper.restore()
        update = self._n_updates + gradient_step + 1
        raise FloatingPointError(
            f"EPR stopped: the actor's action distribution received NaN or inf at update {update} (from the "
            f"observations or the parameters). The parameters and optimizer states were restored to their values "
            f"after update {self._n_updates}, the last finite ones (save() writes those). Common causes: observations "
            "or rewards of a huge magnitude (normalize them, e.g. with VecNormalize), or too large learning rates."
        ) from error

    def gradient_step(
        self,
        data: HistoryReplayBufferSamples,
        extra_observations: Any,
        update_target_heads: bool,
        mode: BonusMode,
        beta: float | th.Tensor,
    ) -> "_TrainLogs":
        """
        One gradient step of Algorithm 1 (steps 4-7) on a batch; ``compile_update`` compiles exactly this function.

        :param data: the batch of windows
        :param extra_observations: the extra negatives o_i ~ p(o) of eq. 18 (None when ``n_extra_negatives=0``)
        :param update_target_heads: whether the target critic heads move this step (``target_update_interval``)
        :param mode: the bonus mode
        :param beta: beta >= 0
        :return: the step's logs (detached tensors)
        """
        logs = _TrainLogs()  # a new one each step: the compiled step's inputs do not change from step to step
        history, next_history = self.encode_windows(data)
        # 4. representation: f~(x_t, a_t) from the online f, eq. 18 (f~ is also the critic's in the joint form)
        f_normalized = self.policy.embed_history(history, data.actions)
        representation_loss = self.representation_loss(f_normalized, data.next_observations, extra_observations)
        actions_pi, log_prob = self.actor.action_log_prob(self.policy.actor_input(history))
        log_prob = log_prob.reshape(-1, 1)
        ent_coef = self.entropy_step(log_prob, logs)
        # 5-6. critic on phi with the TD target of the mode (no bonus, UCB or LCB)
        with th.no_grad():
            phi_target = self.policy.phi_of(history, data.actions, target=True) if self._reads_target_phi(mode) else None
        target_q = self.td_target(data, next_history, ent_coef, phi_target, mode, beta, logs)
        phi: th.Tensor | None = phi_target
        if self.critic_trains_encoder:
            phi = self.policy.phi(scale_gradient(f_normalized, self.critic_encoder_grad_scale))
        assert phi is not None
        critic_loss = soft_q_loss(self.critic(phi), target_q)
        self.representation_and_critic_step(representation_loss + critic_loss)
        # 7. soft actor-critic on the learned Q (Q^ = Q - beta b under the LCB)
        actor_loss = self.actor_loss(history, actions_pi, log_prob, ent_coef, mode, beta)
        self.actor_step(actor_loss)
        self.polyak_updates(update_target_heads)
        logs.add("representation_loss", representation_loss.detach())
        logs.add("critic_loss", critic_loss.detach())
        logs.add("actor_loss", actor_loss.detach())
        return logs

    # ------------------------------------------------------------------ compile_update
    def _compiled_step(self) -> CompiledUpdate:
        """
        The compiled :meth:`gradient_step`, built at the first call (and again if an optimizer's state was replaced,
        e.g. by ``set_parameters``); the learning rates are copied into it at every call.
        """
        if self._compiled_update is None or not self._compiled_adam.is_current():  # type: ignore[has-type]
            kwargs = compile_kwargs(self.compile_update)
            assert kwargs is not None
            optimizers = {"model": self.policy.model_optimizer, "critic": self.policy.critic_optimizer}
            optimizers["actor"] = self.actor.optimizer
            if self.ent_coef_optimizer is not None:
                optimizers["ent_coef"] = self.ent_coef_optimizer
            self._compiled_adam = CompiledAdam(optimizers)  # creates Adam's state now (the step only updates it)
            self._compiled_beta = th.zeros((), device=self.device)
            self._compiled_update = CompiledUpdate(self.gradient_step, kwargs, copy_outputs=_TrainLogs.cloned)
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

    def _reads_target_phi(self, mode: BonusMode) -> bool:
        """phi(x_t, a_t) from the target f feeds the bonus (any mode but "none") and the detached critic."""
        return mode != "none" or not self.critic_trains_encoder

    def sample_batch(self, batch_size: int) -> HistoryReplayBufferSamples:
        """A batch of windows from the replay buffer (normalised like the env, if it is a VecNormalize)."""
        return self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)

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

    def sample_extra_negatives(self) -> Any:
        """``n_extra_negatives`` observations o_i ~ p(o) from the buffer (None when there are none)."""
        if self.n_extra_negatives == 0:
            return None
        return self.replay_buffer.sample_observations(self.n_extra_negatives, env=self._vec_normalize_env)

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
        return representation_loss(f_normalized, g_positive, g_negatives, self.energy_lambda, self.normalization_coef)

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

    def representation_step(self, data: HistoryReplayBufferSamples) -> th.Tensor:
        """One extra update of f and g on eq. 18 alone (``representation_updates > 1``)."""
        history = self.policy.history_features(data.observations, data.history_actions, data.history_mask)
        loss = self.representation_loss(self.policy.embed_history(history, data.actions), data.next_observations)
        self.policy.model_optimizer.zero_grad()
        loss.backward()
        self.policy.model_optimizer.step()
        return loss.detach()

    def entropy_step(self, log_prob: th.Tensor, logs: "_TrainLogs") -> th.Tensor:
        """SAC's entropy coefficient alpha_ent: one step on -log(alpha) (log pi + target entropy) when learned."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            ent_coef = self.ent_coef_tensor
        else:
            ent_coef = th.exp(self.log_ent_coef.detach())
            ent_coef_loss = -(self.log_ent_coef * (log_prob + float(self.target_entropy)).detach()).mean()
            logs.add("ent_coef_loss", ent_coef_loss.detach())
            if th.compiler.is_compiling():  # inside compile_update's step: the same Adam step, traceable
                self._compiled_adam.step(ent_coef_loss, "ent_coef")
                logs.add("ent_coef", ent_coef.detach().reshape(()))
                return ent_coef
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()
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
        logs: "_TrainLogs | None" = None,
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
        phi_next = self.policy.phi_of(next_history, next_actions, target=True)
        next_q = self.critic_target(phi_next).min(dim=1, keepdim=True).values
        rewards = data.rewards
        if mode != "none":
            bonus = self.elliptical_bonus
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

    def representation_and_critic_step(self, loss: th.Tensor) -> None:
        """One step of f, g (and the shared features extractor) and the critic heads on eq. 18 + the TD loss."""
        if th.compiler.is_compiling():  # inside compile_update's step: the same Adam steps, traceable
            self._compiled_adam.step(loss, "model", "critic")
            return
        self.policy.model_optimizer.zero_grad()
        self.policy.critic_optimizer.zero_grad()
        loss.backward()
        self.policy.model_optimizer.step()
        self.policy.critic_optimizer.step()

    def actor_loss(
        self,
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

        :param history: the window features of x_t
        :param actions_pi: a ~ pi(. | x_t), with the actor's graph
        :param log_prob: log pi(a | x_t), ``(B, 1)``
        :param ent_coef: alpha_ent
        :param mode: the bonus mode (only ``"pessimistic"`` changes the actor)
        :param beta: beta >= 0
        """
        policy = self.policy
        history = history.detach()
        with _frozen(policy.history_encoder, policy.observation_encoder, policy.features_extractor, self.critic):
            phi_pi = policy.phi_of(history, actions_pi, target=not self.critic_trains_encoder)
            q_pi = self.critic(phi_pi).min(dim=1, keepdim=True).values
            if mode == "pessimistic":
                bonus = self.elliptical_bonus
                assert bonus is not None, "the pessimistic actor needs the elliptical bonus"
                phi_pi_target = policy.phi_of(history, actions_pi, target=True) if self.critic_trains_encoder else phi_pi
                q_pi = q_pi - beta * bonus(phi_pi_target, differentiable=True).reshape(-1, 1)
            return soft_actor_loss(log_prob, q_pi, ent_coef)

    def actor_step(self, loss: th.Tensor) -> None:
        """One step of the actor."""
        if th.compiler.is_compiling():  # inside compile_update's step: the actor's parameters only
            self._compiled_adam.step(loss, "actor")
            return
        self.actor.optimizer.zero_grad()
        loss.backward()
        self.actor.optimizer.step()

    def polyak_updates(self, update_target_heads: bool) -> None:
        """
        Target heads <- tau (when ``update_target_heads``: every ``target_update_interval`` steps), target f <-
        ``model_tau``.
        """
        policy = self.policy
        if th.compiler.is_compiling():  # inside compile_update's step: in place, one lerp_ per list
            if update_target_heads:
                lerp_polyak(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            lerp_polyak(policy.history_encoder.parameters(), policy.history_encoder_target.parameters(), self.model_tau)
            return
        if update_target_heads:
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(policy.history_encoder.parameters(), policy.history_encoder_target.parameters(), self.model_tau)

    def ood_penalty_step(self) -> th.Tensor:
        """
        The LCB where the critic is queried off the data (``learn_offline(..., ood_penalty=True)``): Q(x_t, a) is
        regressed toward ``min_j Q'_j(x_t, a) - beta b(x_t, a)`` for a ~ pi(x_t) and a ~ U(-1, 1), as PBRL's
        out-of-distribution target, updating the critic heads only.
        """
        bonus, policy = self.elliptical_bonus, self.policy
        if bonus is None:
            raise RuntimeError("ood_penalty_step() needs the elliptical bonus (bonus_coef > 0)")
        data = self.sample_batch(self.batch_size)
        with th.no_grad():
            history = policy.history_features(data.observations, data.history_actions, data.history_mask)
            actions_pi, _ = self.actor.action_log_prob(policy.actor_input(history))
            uniform = th.rand_like(actions_pi) * 2 - 1
            histories, actions = th.cat([history, history]), th.cat([actions_pi, uniform])
            phi_target = policy.phi_of(histories, actions, target=True)
            next_q = policy.critic_target(phi_target).min(dim=1, keepdim=True).values
            target_q = next_q - self._bonus_beta * bonus(phi_target).reshape(-1, 1)
            phi = policy.phi_of(histories, actions) if self.critic_trains_encoder else phi_target
        loss = soft_q_loss(self.critic(phi), target_q)
        policy.critic_optimizer.zero_grad()
        loss.backward()
        policy.critic_optimizer.step()
        return loss.detach()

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
    def bonus_mode(self) -> BonusMode:
        """``"optimistic"`` inside ``learn()``, ``"pessimistic"`` inside ``learn_offline()``, ``"none"`` otherwise."""
        return self._bonus_mode

    @property
    def active_bonus_mode(self) -> BonusMode:
        """The mode that train() applies: ``"none"`` unless a bonus with beta != 0 drives this run."""
        if not self._bonus_attached or self._elliptical_bonus is None or self._bonus_beta == 0.0:
            return "none"
        return self._bonus_mode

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
        return self._bonus_mode == "pessimistic" or self.num_timesteps > self.learning_starts

    @property
    def elliptical_bonus(self) -> EllipticalBonus | None:
        """Sigma and the bonus b it defines (saved with the model), or None."""
        return self._elliptical_bonus

    @property
    def bonus_beta(self) -> float:
        """beta >= 0 of the current run."""
        return self._bonus_beta

    def attach_bonus(self, bonus: EllipticalBonus | None, beta: float) -> None:
        """Install Sigma (None: no bonus) and beta for this run (a :class:`ConfidenceBonusCallback` calls it)."""
        if bonus is not None and bonus.n_features != self.n_random_features:
            raise ValueError(f"The bonus has {bonus.n_features} features, the model's phi {self.n_random_features}")
        if bonus is not None:  # None (beta = 0) leaves a Sigma the model has in place, unused
            self._elliptical_bonus = bonus
            self._has_elliptical_bonus = True
        self._bonus_attached = True
        self.set_bonus_beta(beta)

    def set_bonus_beta(self, beta: float) -> None:
        """beta >= 0 from now on (the mode gives its sign)."""
        if not np.isfinite(beta) or beta < 0:
            raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
        self._bonus_beta = float(beta)

    @contextmanager
    def bonus_mode_scope(self, mode: BonusMode) -> Iterator[None]:
        """
        Run the body in a bonus mode: ``learn()`` runs in ``"optimistic"``, ``learn_offline()`` in
        ``"pessimistic"``, and outside of them the mode is ``"none"``. Use it to call :meth:`train` by hand with a
        bonus (a benchmark, say).

        :param mode: ``"none"``, ``"optimistic"`` or ``"pessimistic"``
        """
        if mode not in ("none", "optimistic", "pessimistic"):
            raise ValueError(f"mode must be 'none', 'optimistic' or 'pessimistic', got {mode!r}")
        previous, self._bonus_mode = self._bonus_mode, mode
        try:
            yield
        finally:
            self._bonus_mode = previous

    @property
    def bonus_attached(self) -> bool:
        """Whether a ConfidenceBonusCallback drives the bonus in this run."""
        return self._bonus_attached

    @th.no_grad()
    def bonus_features_of_buffer(self, max_samples: int) -> tuple[list[th.Tensor], float]:
        """
        phi(x_i, a_i) from the target f (as the TD target reads it) of the stored transitions, for Sigma.

        :param max_samples: M: every transition when there are at most M, otherwise M drawn uniformly
        :return: the chunks of phi, and the weight N / M of each row (1.0 when all are read)
        """
        chunks, weight = self.replay_buffer.stored_transitions(max_samples, env=self._vec_normalize_env)
        was_training = self.policy.training
        self.policy.set_training_mode(False)
        policy = self.policy
        features = [
            policy.phi_of(policy.history_features(s.observations, s.history_actions, s.history_mask), s.actions, target=True)
            for s in chunks
        ]
        self.policy.set_training_mode(was_training)
        return features, weight

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's, plus a ConfidenceBonusCallback when ``bonus_coef != 0`` (it steps aside if you passed one)."""
        self._bonus_attached = False
        self._bonus_beta = 0.0
        if self.bonus_coef != 0.0:
            automatic = ConfidenceBonusCallback(fallback=True)
            if callback is None:
                callback = automatic
            elif isinstance(callback, list):
                callback = [*callback, automatic]
            else:
                callback = [callback, automatic]  # type: ignore[list-item]
        return super()._init_callback(callback, progress_bar)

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
        self._offline_source = None  # the buffer now also holds collected transitions
        with self.bonus_mode_scope("optimistic"), watch_subproc_workers(self.env):
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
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
        return load_offline_buffer(dataset, self)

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
            actions toward ``Q' - beta * b`` (see :meth:`ood_penalty_step`); off by default
        :param replace_buffer: allow replacing a replay buffer that holds transitions
        :return: the trained model
        """
        if isinstance(gradient_steps, bool) or int(gradient_steps) < 1:
            raise ValueError(f"gradient_steps must be a positive integer, got {gradient_steps!r}")
        self.replay_buffer = self._offline_buffer(dataset, replace_buffer)
        with self.bonus_mode_scope("pessimistic"):
            total, callback = self._setup_learn(int(gradient_steps), callback, reset_num_timesteps, tb_log_name, progress_bar)
            callback.on_training_start(locals(), globals())
            while self.num_timesteps < total:
                self.train(gradient_steps=1, batch_size=self.batch_size)
                if ood_penalty and self.active_bonus_mode == "pessimistic":
                    self.logger.record("train/ood_penalty_loss", self.ood_penalty_step().item())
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

    def _offline_buffer(self, dataset: Any, replace_buffer: bool) -> HistoryReplayBuffer:
        """The buffer learn_offline() trains on: the given one, the current one (same dataset), or a new one."""
        current = getattr(self, "replay_buffer", None)
        if isinstance(dataset, HistoryReplayBuffer):
            check_buffer_fits(dataset, self)
            buffer = dataset
        elif current is not None and self._offline_source is not None and _same_source(dataset, self._offline_source):
            return current
        else:
            buffer = None
        occupied = current is not None and current is not buffer and current.stored_size() > 0
        if occupied and not replace_buffer:
            assert current is not None
            raise ValueError(
                f"learn_offline() would replace the replay buffer, which holds {current.stored_size()} transitions "
                "(collected by learn(), loaded, or another dataset). Save it with save_replay_buffer() and pass "
                "replace_buffer=True, or pass model.replay_buffer to continue training on it."
            )
        if buffer is None:
            buffer = self.load_offline_dataset(dataset)
            self._offline_source = dataset if isinstance(dataset, str | pathlib.Path) else _Identity(dataset)
        return buffer

    # ------------------------------------------------------------------ saving
    def _excluded_save_params(self) -> list[str]:
        excluded = ["actor", "critic", "critic_target", "_rollout_window", "_elliptical_bonus", "_offline_source"]
        excluded += ["_compiled_update", "_compiled_adam", "_compiled_beta", "_last_finite_state"]  # rebuilt at train()
        excluded += ["_previous_predict_without_state", "_warned_predict_without_state"]  # per model, not saved
        excluded += ["_warned_large_rewards"]
        return [*super()._excluded_save_params(), *excluded]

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

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Load a replay buffer saved by ``save_replay_buffer``, after checking that it fits the model: a
        :class:`HistoryReplayBuffer` with the model's history length, spaces and number of envs. A buffer that
        does not fit raises a clear error and the model keeps its current buffer.

        :param path: the pickle file (``.pkl`` is added when the path has no suffix), or an open binary stream
        :param truncate_last_traj: unused (for HER in SB3; EPR ends the stored episodes when the env is reset)
        """
        buffer = load_from_pkl(path, self.verbose)
        check_buffer_fits(buffer, self, online=True)
        buffer.device = self.device  # the saved device may not exist here (as SB3 does)
        self.replay_buffer = buffer

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "policy.critic_optimizer", "policy.model_optimizer"]
        if self._elliptical_bonus is not None:
            state_dicts.append("_elliptical_bonus")  # Sigma, its factor and its last refresh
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
