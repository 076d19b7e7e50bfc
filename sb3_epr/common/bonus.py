"""
The elliptical confidence bonus of eq. 19, its settings, and the callback that keeps it fresh.

.. math::
    b(x, a) = \\sqrt{\\phi(x, a)^\\top \\Sigma^{-1} \\phi(x, a)}, \\qquad
    \\Sigma = \\lambda_b I + \\sum_i \\phi(x_i, a_i) \\phi(x_i, a_i)^\\top

The algorithm owns Sigma (an :class:`EllipticalBonus`, saved with the model) and applies it with the sign of its
mode: ``learn()`` is optimistic (UCB, ``r + beta b``), ``learn_offline()`` pessimistic (LCB in PEVI's form,
``Q^ = Q - beta b`` at every action read). :class:`ConfidenceBonusCallback` is the user's handle on beta's schedule
and on when Sigma is refreshed; it talks to the algorithm only through the :class:`BonusHost` protocol and the
model's :class:`BonusState`.

Nothing here imports ``sb3_epr.epr``.
"""

import dataclasses
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal, Protocol, cast

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from torch import nn

BonusMode = Literal["none", "optimistic", "pessimistic"]
SIGMA_MODES = ("rebuild", "decay")
BETA_SCHEDULES = ("constant", "linear")


@dataclass(frozen=True)
class BonusSettings:
    """
    The settings of the bonus, with their defaults and their checks (the one home of both).

    :param coef: beta >= 0, the bonus coefficient (its sign comes from the mode, never from here); 0: no bonus
    :param ridge: lambda_b > 0 of Sigma = lambda_b I + sum_i phi_i phi_i^T
    :param refresh_interval: K, gradient updates between two refreshes of Sigma (after a warm-up at 1, 2, 4, ...)
    :param sigma_mode: ``"rebuild"`` (Sigma from scratch with the current target f over the buffer every K updates)
        or ``"decay"`` (decayed accumulation of the replayed batches, refactored every K updates)
    :param decay: the decay of Sigma per update in ``"decay"`` mode
    :param rebuild_samples: M, the most buffer transitions a rebuild reads (weighted N / M when N > M)
    :param schedule: beta's schedule: ``"constant"``, ``"linear"`` (down to 0 at the end of the run) or a callable
        ``progress_remaining -> factor``
    """

    coef: float = 0.0
    ridge: float = 1.0
    refresh_interval: int = 1000
    sigma_mode: str = "rebuild"
    decay: float = 0.999
    rebuild_samples: int = 10_000
    schedule: str | Callable[[float], float] = "constant"

    def __post_init__(self) -> None:
        if not np.isfinite(self.ridge) or self.ridge <= 0:
            raise ValueError(
                f"bonus_ridge (lambda_b) must be a finite number > 0 (Sigma = lambda_b I + ...), got {self.ridge!r}"
            )
        if not np.isfinite(self.coef) or self.coef < 0:
            raise ValueError(
                f"bonus_coef (beta) must be a finite number >= 0 (learn() adds beta*b, learn_offline() subtracts it), "
                f"got {self.coef!r}"
            )
        if isinstance(self.refresh_interval, bool) or int(self.refresh_interval) < 1:
            raise ValueError(f"bonus_refresh_interval (K) must be a positive integer, got {self.refresh_interval!r}")
        if self.sigma_mode not in SIGMA_MODES:
            raise ValueError(f"bonus_sigma_mode must be one of {SIGMA_MODES}, got {self.sigma_mode!r}")
        if not 0.0 < self.decay <= 1.0:
            raise ValueError(f"bonus_decay must be in (0, 1], got {self.decay!r}")
        if isinstance(self.rebuild_samples, bool) or int(self.rebuild_samples) < 1:
            raise ValueError(f"bonus_rebuild_samples (M) must be a positive integer, got {self.rebuild_samples!r}")
        if not callable(self.schedule) and self.schedule not in BETA_SCHEDULES:
            raise ValueError(
                f"bonus_schedule must be one of {BETA_SCHEDULES} or a callable of progress, got {self.schedule!r}"
            )

    def beta(self, progress_remaining: float) -> float:
        """beta at this point of the run (``progress_remaining`` goes from 1 to 0), >= 0."""
        if callable(self.schedule):
            factor = float(self.schedule(progress_remaining))
        elif self.schedule == "linear":
            factor = progress_remaining
        else:
            factor = 1.0
        return self.coef * factor


BONUS_DEFAULTS = BonusSettings()


class EllipticalBonus(nn.Module):
    """
    Sigma = lambda_b I + sum_i phi_i phi_i^T over the random features phi (eq. 19), and the bonus it defines.

    An ``nn.Module`` of buffers only, so that Sigma, its factor and the update of its last refresh are saved with
    the model and loaded back exactly:

    * Sigma's data part ``sum_i phi_i phi_i^T`` is accumulated in float64 (:meth:`add`, :meth:`rebuild`);
      lambda_b I is added when factorising.
    * :meth:`refresh` computes the lower Cholesky factor C (Sigma = C C^T) in float64 once and caches it in
      ``solve_dtype``; nothing is ever inverted explicitly.
    * :meth:`forward` costs one n x n triangular solve for the whole batch: b = ||C^{-1} phi^T||.

    :param n_features: n, the size of phi
    :param ridge: lambda_b > 0, the ridge of Sigma
    :param solve_dtype: dtype of the cached factor and of the per-batch triangular solve. float32 halves the
        per-batch cost and keeps ~1e-5 relative accuracy, since the solve's error grows with
        cond(C) = sqrt(cond(Sigma)).
    :param device: where Sigma and the factor live
    """

    data_matrix: th.Tensor
    factor: th.Tensor
    count: th.Tensor
    last_refresh: th.Tensor
    ridge_value: th.Tensor

    def __init__(
        self,
        n_features: int,
        ridge: float = BONUS_DEFAULTS.ridge,
        solve_dtype: th.dtype = th.float32,
        device: th.device | str = "cpu",
    ):
        super().__init__()
        dataclasses.replace(BONUS_DEFAULTS, ridge=ridge)  # checks lambda_b
        if isinstance(n_features, bool) or int(n_features) < 1:
            raise ValueError(f"n_features (n) must be a positive integer, got {n_features!r}")
        self.n_features = int(n_features)
        n = self.n_features
        self.register_buffer("ridge_value", th.tensor(float(ridge), dtype=th.float64, device=device))  # lambda_b
        self.register_buffer("data_matrix", th.zeros(n, n, dtype=th.float64, device=device))
        # The factor of Sigma = lambda_b I before any data: sqrt(lambda_b) I
        self.register_buffer("factor", (float(ridge) ** 0.5) * th.eye(n, dtype=solve_dtype, device=device))
        self.register_buffer("count", th.zeros((), dtype=th.float64, device=device))  # effective number of phi_i
        self.register_buffer("last_refresh", th.full((), -1, dtype=th.int64, device=device))  # -1: never refreshed
        self.replay_decay: float | None = None  # in "decay" mode, Sigma also accumulates the replayed batches
        self.n_factorizations = 0

    @property
    def device(self) -> th.device:
        return self.data_matrix.device

    @property
    def ridge(self) -> float:
        """lambda_b (a buffer, so that it is saved with Sigma)."""
        return float(self.ridge_value)

    @property
    def sigma(self) -> th.Tensor:
        """Sigma = lambda_b I + sum_i phi_i phi_i^T, float64 ``(n, n)``."""
        return self.data_matrix + self.ridge * th.eye(self.n_features, dtype=th.float64, device=self.device)

    @property
    def is_refreshed(self) -> bool:
        """Whether the factor was computed from data at least once (see :meth:`mark_refreshed`)."""
        return int(self.last_refresh) >= 0

    def mark_refreshed(self, update: int) -> None:
        """Record the gradient update at which Sigma was last refreshed (saved with the model)."""
        self.last_refresh.fill_(int(update))

    def reset(self) -> None:
        """Forget every phi: Sigma = lambda_b I."""
        self.data_matrix.zero_()
        self.count.zero_()

    @th.no_grad()
    def add(self, phi: th.Tensor, decay: float = 1.0, weight: float = 1.0) -> None:
        """
        Sigma_data <- decay * Sigma_data + weight * sum_i phi_i phi_i^T (float64; the factor is not refreshed).

        :param phi: ``(B, n)``
        :param decay: multiplies what is already in Sigma (1.0: plain accumulation)
        :param weight: multiplies the new outer products (e.g. N / M when M samples stand for N transitions)
        """
        phi64 = phi.detach().reshape(-1, self.n_features).to(device=self.device, dtype=th.float64)
        if decay != 1.0:
            self.data_matrix.mul_(decay)
            self.count.mul_(decay)
        self.data_matrix.addmm_(phi64.T, phi64, alpha=weight)
        self.count.add_(weight * phi64.shape[0])

    def observe(self, phi: th.Tensor) -> None:
        """A replayed batch's phi: accumulated with ``replay_decay`` in ``"decay"`` mode, ignored otherwise."""
        if self.replay_decay is not None:
            self.add(phi, decay=self.replay_decay)

    def rebuild(self, phi_chunks: list[th.Tensor] | th.Tensor, weight: float = 1.0) -> None:
        """Sigma = lambda_b I + weight * sum_i phi_i phi_i^T over the given features only, then refresh the factor."""
        self.reset()
        for chunk in [phi_chunks] if isinstance(phi_chunks, th.Tensor) else phi_chunks:
            self.add(chunk, weight=weight)
        self.refresh()

    @th.no_grad()
    def refresh(self) -> None:
        """Factorise Sigma (float64 Cholesky) and cache the factor; a tiny jitter is added only if it fails."""
        sigma = self.sigma
        factor, info = th.linalg.cholesky_ex(sigma)
        jitter = 1e-10 * max(1.0, float(sigma.diagonal().max()))
        while int(info) != 0:  # only reachable through round-off with a tiny lambda_b
            eye = th.eye(self.n_features, dtype=th.float64, device=self.device)
            factor, info = th.linalg.cholesky_ex(sigma + jitter * eye)
            jitter *= 10.0
        self.factor.copy_(factor.to(self.factor.dtype))
        self.n_factorizations += 1

    def forward(self, phi: th.Tensor, differentiable: bool = False) -> th.Tensor:
        """
        b = sqrt(phi^T Sigma^{-1} phi) of each row, with the cached factor (one triangular solve for the batch).

        :param phi: ``(B, n)``
        :param differentiable: keep phi's graph, so that b can be back-propagated to whatever made phi (the LCB's
            actor loss); Sigma and its factor are constants either way
        :return: b, ``(B,)``, in phi's dtype and device
        """
        rhs = (phi if differentiable else phi.detach()).to(device=self.device, dtype=self.factor.dtype).T  # (n, B)
        z = th.linalg.solve_triangular(self.factor, rhs, upper=False)
        # b > 0 always (Sigma is finite, phi > 0), so the square root's gradient is finite
        return z.pow(2).sum(dim=0).sqrt().to(device=phi.device, dtype=phi.dtype)



class BonusState:
    """
    The bonus of one model while it trains: Sigma (an :class:`EllipticalBonus`, saved with the model), beta >= 0,
    the mode that gives beta's sign, and whether a :class:`ConfidenceBonusCallback` drives the current run. The
    algorithm holds one and reads it in its TD target; the callback installs Sigma and beta through it.

    :param n_features: n, the size of phi (a Sigma of another size is refused)
    :param elliptical_bonus: Sigma, if the model has one already (None: no bonus)
    :param unsupported: why this model cannot take a Sigma (None: it can); :meth:`attach` then refuses one with
        this message
    """

    def __init__(self, n_features: int, elliptical_bonus: EllipticalBonus | None = None,
                 unsupported: str | None = None):
        self.n_features = int(n_features)
        self.elliptical_bonus = elliptical_bonus
        self.unsupported = unsupported
        self.beta = 0.0
        self.mode: BonusMode = "none"
        self.attached = False

    @property
    def active_mode(self) -> BonusMode:
        """The mode that training applies: ``"none"`` unless a Sigma with beta != 0 drives this run."""
        if not self.attached or self.elliptical_bonus is None or self.beta == 0.0:
            return "none"
        return self.mode

    def attach(self, bonus: EllipticalBonus | None, beta: float) -> None:
        """Install Sigma (None: keep the model's, unused when beta = 0) and beta for this run."""
        if bonus is not None and self.unsupported is not None:
            raise ValueError(self.unsupported)
        if bonus is not None and bonus.n_features != self.n_features:
            raise ValueError(f"The bonus has {bonus.n_features} features, the model's phi {self.n_features}")
        if bonus is not None:
            self.elliptical_bonus = bonus
        self.attached = True
        self.set_beta(beta)

    def detach(self) -> None:
        """No callback drives the bonus (the start of every run, before the callbacks are set up)."""
        self.attached = False
        self.beta = 0.0

    def set_beta(self, beta: float) -> None:
        """beta >= 0 from now on (the mode gives its sign)."""
        if not np.isfinite(beta) or beta < 0:
            raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
        self.beta = float(beta)

    @contextmanager
    def mode_scope(self, mode: BonusMode) -> Iterator[None]:
        """
        Run the body in a bonus mode: ``learn()`` runs in ``"optimistic"``, ``learn_offline()`` in
        ``"pessimistic"``, and outside of them the mode is ``"none"``. Use it to call ``train()`` by hand with a
        bonus (a benchmark, say).

        :param mode: ``"none"``, ``"optimistic"`` or ``"pessimistic"``
        """
        if mode not in ("none", "optimistic", "pessimistic"):
            raise ValueError(f"mode must be 'none', 'optimistic' or 'pessimistic', got {mode!r}")
        previous, self.mode = self.mode, mode
        try:
            yield
        finally:
            self.mode = previous


class BonusHost(Protocol):
    """What :class:`ConfidenceBonusCallback` needs of the algorithm (EPR implements it), and all that it uses."""

    @property
    def bonus_state(self) -> BonusState: ...

    @property
    def bonus_settings(self) -> BonusSettings: ...

    @property
    def num_updates(self) -> int: ...

    @property
    def progress_remaining(self) -> float: ...

    @property
    def updates_begun(self) -> bool:
        """Whether gradient updates run from now on (after the warm-up online, at once offline)."""
        ...

    def bonus_features_of_buffer(self, max_samples: int) -> tuple[list[th.Tensor], float]: ...


class ConfidenceBonusCallback(BaseCallback):
    """
    Drive the elliptical bonus of eq. 19 during ``learn()`` (optimism) or ``learn_offline()`` (pessimism): beta's
    schedule, and when Sigma is refreshed.

    EPR adds one automatically when ``bonus_coef != 0``; pass your own instance to change the schedule or the
    refresh (yours then replaces the automatic one). Every argument left to None takes the model's ``bonus_*``
    setting.

    **How Sigma stays meaningful while phi drifts** (``sigma_mode``):

    * ``"rebuild"`` (default): every K updates, Sigma is rebuilt from scratch with the *current* target f on the
      replay buffer: all stored transitions when there are at most M of them, otherwise M sampled ones weighted by
      N / M. This is eq. 19 as written (a sum over the whole dataset D with one consistent phi), and it stays
      count-based: the bonus keeps shrinking like 1/sqrt(N) as data arrive.
    * ``"decay"``: Sigma <- decay * Sigma + sum over each replayed batch, refactored every K updates. Replayed
      transitions are counted each time they are drawn, and the effective count saturates at B / (1 - decay), so
      the bonus stops shrinking with more data.

    **Save/load**: Sigma, its factor and the update of its last refresh belong to the model and are saved with it;
    after ``EPR.load`` the bonus is the one that was saved, and the next refresh follows the same schedule.

    :param bonus_coef: beta >= 0 (a magnitude; the sign comes from the mode)
    :param ridge: lambda_b > 0
    :param refresh_interval: K, updates between two refreshes, reached after a geometric warm-up (1, 2, 4, ...)
    :param sigma_mode: ``"rebuild"`` or ``"decay"`` (see above)
    :param decay: the decay of ``"decay"`` mode
    :param rebuild_samples: M, the most transitions read by a rebuild
    :param schedule: beta's schedule over the run: ``"constant"``, ``"linear"`` or a callable
        ``progress_remaining -> factor``
    :param solve_dtype: dtype of the per-batch triangular solve (see :class:`EllipticalBonus`)
    :param verbose: verbosity
    :param fallback: the automatic callback that EPR adds: it steps aside when another ConfidenceBonusCallback
        drives the run
    """

    def __init__(
        self,
        bonus_coef: float | None = None,
        ridge: float | None = None,
        refresh_interval: int | None = None,
        sigma_mode: str | None = None,
        decay: float | None = None,
        rebuild_samples: int | None = None,
        schedule: str | Callable[[float], float] | None = None,
        solve_dtype: th.dtype = th.float32,
        verbose: int = 0,
        fallback: bool = False,
    ):
        super().__init__(verbose)
        self.fallback = fallback
        self.active = False
        overrides = dict(
            coef=bonus_coef,
            ridge=ridge,
            refresh_interval=refresh_interval,
            sigma_mode=sigma_mode,
            decay=decay,
            rebuild_samples=rebuild_samples,
            schedule=schedule,
        )
        self.overrides: dict[str, Any] = {key: value for key, value in overrides.items() if value is not None}
        dataclasses.replace(BONUS_DEFAULTS, **self.overrides)  # checks them now, before any training
        self.solve_dtype = solve_dtype
        self.settings = BONUS_DEFAULTS
        self.beta = 0.0
        self.n_rebuilds = 0

    @property
    def host(self) -> BonusHost:
        return cast(BonusHost, self.model)

    @property
    def bonus(self) -> EllipticalBonus | None:
        """The model's Sigma that this callback drives (None when it drives none: beta = 0, or stepped aside)."""
        return self.host.bonus_state.elliptical_bonus if self.active else None

    def _init_callback(self) -> None:
        host = self.host
        state = host.bonus_state
        self.active = False
        if self.fallback and state.attached:
            return  # another ConfidenceBonusCallback drives this run
        self.settings = dataclasses.replace(host.bonus_settings, **self.overrides)
        if self.settings.coef == 0.0:
            state.attach(None, 0.0)  # nothing to add: no Sigma is built
            return
        bonus = state.elliptical_bonus
        compatible = (
            bonus is not None
            and bonus.n_features == state.n_features
            and bonus.ridge == self.settings.ridge
            and bonus.factor.dtype == self.solve_dtype
        )
        if not compatible:
            bonus = EllipticalBonus(state.n_features, self.settings.ridge, self.solve_dtype, self._device())
        assert bonus is not None
        bonus.replay_decay = self.settings.decay if self.settings.sigma_mode == "decay" else None
        self.beta = self.settings.beta(host.progress_remaining)
        state.attach(bonus, self.beta)
        self.active = True

    def _device(self) -> th.device:
        return self.model.device

    # ------------------------------------------------------------------ Sigma
    @th.no_grad()
    def rebuild(self) -> None:
        """Sigma from the replay buffer with the current target f (every stored step if there are at most M)."""
        assert self.bonus is not None
        chunks, weight = self.host.bonus_features_of_buffer(self.settings.rebuild_samples)
        self.bonus.rebuild(chunks, weight=weight)
        self.n_rebuilds += 1

    def refresh(self) -> None:
        """Rebuild Sigma (``"rebuild"``) or refactor the decayed Sigma (``"decay"``; rebuilt if still empty)."""
        assert self.bonus is not None
        if self.settings.sigma_mode == "rebuild" or float(self.bonus.count) == 0.0:
            self.rebuild()
        else:
            self.bonus.refresh()
        self.bonus.mark_refreshed(self.host.num_updates)

    def current_interval(self) -> int:
        """
        Updates until the next refresh: min(K, u), u being the update count at the last refresh (at least 1).

        f moves fastest at the start of training, so Sigma is refreshed after 1, 2, 4, 8, ... updates until the
        interval reaches K; a run resumed from a trained model (u >= K) uses K at once.
        """
        assert self.bonus is not None
        return max(1, min(self.settings.refresh_interval, int(self.bonus.last_refresh)))

    def refresh_due(self) -> bool:
        """Whether Sigma must be refreshed before the next update."""
        if self.bonus is None:
            return False
        if not self.bonus.is_refreshed:
            return True
        return self.host.num_updates - int(self.bonus.last_refresh) >= self.current_interval()

    # ------------------------------------------------------------------ events
    def _refresh_if_due(self) -> None:
        # Sigma is built from data just before the first update reads it (online: at the end of the warm-up)
        if self.host.updates_begun and self.refresh_due():
            self.refresh()

    def _on_training_start(self) -> None:
        if self.bonus is not None:
            self._refresh_if_due()

    def _on_step(self) -> bool:
        if self.bonus is None:
            return True
        self.beta = self.settings.beta(self.host.progress_remaining)
        self.host.bonus_state.set_beta(self.beta)
        self._refresh_if_due()
        return True
