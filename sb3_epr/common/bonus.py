"""
The elliptical confidence bonus of eq. 19 and the callback that keeps it fresh.

.. math::
    b(x, a) = \\sqrt{\\phi(x, a)^\\top \\Sigma^{-1} \\phi(x, a)}, \\qquad
    \\Sigma = \\lambda_b I + \\sum_i \\phi(x_i, a_i) \\phi(x_i, a_i)^\\top

Online, ``r + beta * b(x_t, a_t)`` is the optimistic reward of the TD target (UCB). Offline, the pessimistic
reward ``r - beta * b`` is planned with in PEVI's form (Jin et al., 2021): the critic fits the TD target of
Q^ = Q - beta * b, and Q^ is what the target reads at the next action and the actor maximises (LCB), so the
penalty reaches every action and not only the dataset's.

Nothing here imports ``sb3_epr.epr``: the callback reads the model duck-typed (``replay_buffer``, ``policy``,
``reward_bonus``, ``bonus_coef_value`` and the ``bonus_*`` settings).
"""

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

if TYPE_CHECKING:  # pragma: no cover
    from sb3_epr.epr.epr import EPR

SIGMA_MODES = ("rebuild", "decay")
BETA_SCHEDULES = ("constant", "linear")


class EllipticalBonus:
    """
    Sigma = lambda_b I + sum_i phi_i phi_i^T over the random features phi (eq. 19), and the bonus it defines.

    * Sigma's data part ``sum_i phi_i phi_i^T`` is accumulated in float64 (:meth:`add` with an optional decay, or
      :meth:`rebuild` from a set of features); lambda_b I is added when factorising.
    * :meth:`refresh` computes the lower Cholesky factor C (Sigma = C C^T) in float64 once and caches it (cast to
      ``solve_dtype``); nothing is ever inverted explicitly.
    * :meth:`__call__` costs one n x n triangular solve for the whole batch: z = C^{-1} phi^T with
      ``torch.linalg.solve_triangular``, b = ||z||, since phi^T Sigma^{-1} phi = ||C^{-1} phi||^2.

    :param n_features: n, the size of phi
    :param ridge: lambda_b > 0, the ridge of Sigma
    :param solve_dtype: dtype of the cached factor and of the per-batch triangular solve. The factor itself is
        always computed in float64 from a float64 Sigma; float32 halves the per-batch cost (at n = 1024 the float64
        solve alone would take ~17% of an update on one CPU thread) and keeps ~1e-5 relative accuracy because the
        solve's error grows with cond(C) = sqrt(cond(Sigma)), not with cond(Sigma).
    :param device: where Sigma and the factor live
    """

    def __init__(
        self,
        n_features: int,
        ridge: float = 1.0,
        solve_dtype: th.dtype = th.float32,
        device: th.device | str = "cpu",
    ):
        check_bonus_arguments(ridge=ridge)
        if isinstance(n_features, bool) or int(n_features) < 1:
            raise ValueError(f"n_features (n) must be a positive integer, got {n_features!r}")
        self.n_features = int(n_features)
        self.ridge = float(ridge)
        self.solve_dtype = solve_dtype
        self.device = th.device(device)
        self.data_matrix = th.zeros(self.n_features, self.n_features, dtype=th.float64, device=self.device)
        self.count = 0.0  # effective number of phi_i in Sigma (decayed like Sigma)
        self.factor: th.Tensor | None = None  # cached lower Cholesky factor of Sigma, in solve_dtype
        self.n_factorizations = 0

    @property
    def sigma(self) -> th.Tensor:
        """Sigma = lambda_b I + sum_i phi_i phi_i^T, float64 ``(n, n)``."""
        return self.data_matrix + self.ridge * th.eye(self.n_features, dtype=th.float64, device=self.device)

    def _as_float64(self, phi: th.Tensor) -> th.Tensor:
        phi = phi.detach().reshape(-1, self.n_features)
        return phi.to(device=self.device, dtype=th.float64)

    def reset(self) -> None:
        """Forget every phi: Sigma = lambda_b I."""
        self.data_matrix.zero_()
        self.count = 0.0
        self.factor = None

    def add(self, phi: th.Tensor, decay: float = 1.0, weight: float = 1.0) -> None:
        """
        Sigma_data <- decay * Sigma_data + weight * sum_i phi_i phi_i^T (float64; the factor is not refreshed).

        :param phi: ``(B, n)``
        :param decay: multiplies what is already in Sigma (1.0: plain accumulation)
        :param weight: multiplies the new outer products (e.g. N / M when M samples stand for N transitions)
        """
        phi64 = self._as_float64(phi)
        if decay != 1.0:
            self.data_matrix.mul_(decay)
            self.count *= decay
        self.data_matrix.addmm_(phi64.T, phi64, alpha=weight)
        self.count += weight * phi64.shape[0]

    def rebuild(self, phi_chunks: list[th.Tensor] | th.Tensor, weight: float = 1.0) -> None:
        """Sigma = lambda_b I + weight * sum_i phi_i phi_i^T over the given features only, then refresh the factor."""
        self.reset()
        for chunk in [phi_chunks] if isinstance(phi_chunks, th.Tensor) else phi_chunks:
            self.add(chunk, weight=weight)
        self.refresh()

    def refresh(self) -> None:
        """Factorise Sigma (float64 Cholesky) and cache the factor; a tiny jitter is added only if it fails."""
        sigma = self.sigma
        factor, info = th.linalg.cholesky_ex(sigma)
        jitter = 1e-10 * max(1.0, float(sigma.diagonal().max()))
        while int(info) != 0:  # only reachable through round-off with a tiny lambda_b
            eye = th.eye(self.n_features, dtype=th.float64, device=self.device)
            factor, info = th.linalg.cholesky_ex(sigma + jitter * eye)
            jitter *= 10.0
        self.factor = factor.to(self.solve_dtype)
        self.n_factorizations += 1

    def __call__(self, phi: th.Tensor, differentiable: bool = False) -> th.Tensor:
        """
        b = sqrt(phi^T Sigma^{-1} phi) of each row, with the cached factor (one triangular solve for the batch).

        :param phi: ``(B, n)``
        :param differentiable: keep phi's graph, so that b can be back-propagated to whatever made phi (the LCB's
            actor loss); Sigma and its factor are constants either way
        :return: b, ``(B,)``, in phi's dtype and device
        """
        if self.factor is None:
            self.refresh()
        assert self.factor is not None
        rhs = (phi if differentiable else phi.detach()).to(device=self.device, dtype=self.solve_dtype).T  # (n, B)
        z = th.linalg.solve_triangular(self.factor, rhs, upper=False)
        # b > 0 always (Sigma is finite, phi > 0), so the square root's gradient is finite
        return z.pow(2).sum(dim=0).sqrt().to(device=phi.device, dtype=phi.dtype)

    def state_dict(self) -> dict[str, Any]:
        return {"data_matrix": self.data_matrix.clone(), "count": self.count, "ridge": self.ridge}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.data_matrix = state["data_matrix"].to(device=self.device, dtype=th.float64).clone()
        self.count = float(state["count"])
        self.ridge = float(state["ridge"])
        self.factor = None


def check_bonus_arguments(
    ridge: float = 1.0,
    bonus_coef: float = 0.0,
    refresh_interval: int = 1,
    sigma_mode: str = "rebuild",
    decay: float = 1.0,
    rebuild_samples: int = 1,
    schedule: str | Callable[[float], float] = "constant",
) -> None:
    """Raise a ValueError naming the bad bonus argument (called by EPR's constructor and the callback)."""
    if not np.isfinite(ridge) or ridge <= 0:
        raise ValueError(f"bonus_ridge (lambda_b) must be a finite number > 0 (Sigma = lambda_b I + ...), got {ridge!r}")
    if not np.isfinite(bonus_coef) or bonus_coef < 0:
        raise ValueError(
            f"bonus_coef (beta) must be a finite number >= 0 (learn() adds beta*b, learn_offline() subtracts it), "
            f"got {bonus_coef!r}"
        )
    if isinstance(refresh_interval, bool) or int(refresh_interval) < 1:
        raise ValueError(f"bonus_refresh_interval (K) must be a positive integer, got {refresh_interval!r}")
    if sigma_mode not in SIGMA_MODES:
        raise ValueError(f"bonus_sigma_mode must be one of {SIGMA_MODES}, got {sigma_mode!r}")
    if not 0.0 < decay <= 1.0:
        raise ValueError(f"bonus_decay must be in (0, 1], got {decay!r}")
    if isinstance(rebuild_samples, bool) or int(rebuild_samples) < 1:
        raise ValueError(f"bonus_rebuild_samples (M) must be a positive integer, got {rebuild_samples!r}")
    if not callable(schedule) and schedule not in BETA_SCHEDULES:
        raise ValueError(f"bonus_schedule must be one of {BETA_SCHEDULES} or a callable of progress, got {schedule!r}")


class OptimismBonusCallback(BaseCallback):
    """
    Attach the elliptical bonus of eq. 19 to an EPR model, keep Sigma fresh and apply beta.

    EPR adds one automatically when ``bonus_coef != 0`` (as SB3 adds its progress-bar callback); pass your own
    instance to ``learn()`` / ``learn_offline()`` to change the schedule or the refresh. Every argument left to
    None takes the model's ``bonus_*`` setting.

    **How Sigma stays meaningful while phi drifts** (``sigma_mode``):

    * ``"rebuild"`` (default): every K updates, Sigma is rebuilt from scratch with the *current* target f on the
      replay buffer: all stored transitions when there are at most M of them, otherwise M sampled ones weighted by
      N / M, so Sigma ~ lambda_b I + sum over all N stored (x_i, a_i). This is eq. 19 as written (a sum over the
      whole dataset D, with one consistent phi), it stays count-based (the bonus keeps shrinking like 1/sqrt(N) as
      data arrives) and it never mixes features from different f's. Its cost, M n^2 flops plus a Cholesky every K
      updates, is small per update. Offline, with a dataset of at most M transitions, it is exact.
    * ``"decay"``: Sigma <- decay * Sigma + sum over each replayed batch; the factor is refreshed every K updates.
      Old, stale features fade, but replayed transitions are counted again each time they are drawn, and the
      effective count saturates at B / (1 - decay), so the bonus stops shrinking with more data: no longer the
      count-based bonus of eq. 19. It costs one B x n x n product per update.

    **Save/load**: callbacks are not saved with the model, and neither is Sigma: after ``EPR.load`` (and
    ``load_replay_buffer``), the callback attached by the next ``learn()`` *rebuilds* Sigma from the buffer with the
    loaded f at the first update (in ``"decay"`` mode it restarts from the buffer the same way).

    :param bonus_coef: beta >= 0 (the magnitude; its sign comes from the mode: + in learn(), - in learn_offline())
    :param ridge: lambda_b > 0
    :param refresh_interval: K, updates between two rebuilds / factorisations, reached after a geometric warm-up
        (refreshes after 1, 2, 4, ... updates; see :meth:`current_interval`)
    :param sigma_mode: ``"rebuild"`` or ``"decay"`` (see above)
    :param decay: the decay of ``"decay"`` mode
    :param rebuild_samples: M, the most transitions read by a rebuild
    :param schedule: beta's schedule over the run: ``"constant"``, ``"linear"`` (beta * progress_remaining, from
        beta down to 0) or a callable ``progress_remaining -> factor``
    :param pessimistic: subtract the bonus (LCB) instead of adding it (None: LCB in learn_offline(), UCB in learn())
    :param solve_dtype: dtype of the per-batch triangular solve (see :class:`EllipticalBonus`)
    :param verbose: verbosity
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
        pessimistic: bool | None = None,
        solve_dtype: th.dtype = th.float32,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        self._overrides: dict[str, Any] = dict(
            bonus_coef=bonus_coef,
            ridge=ridge,
            refresh_interval=refresh_interval,
            sigma_mode=sigma_mode,
            decay=decay,
            rebuild_samples=rebuild_samples,
            schedule=schedule,
        )
        check_bonus_arguments(**{key: value for key, value in self._overrides.items() if value is not None})
        self.pessimistic = pessimistic
        self.solve_dtype = solve_dtype
        self.bonus: EllipticalBonus | None = None
        self.sign = 1.0
        self.beta = 0.0
        self._last_refresh: int | None = None
        self.n_rebuilds = 0

    # ------------------------------------------------------------------ settings
    def _setting(self, name: str, model_name: str, default: Any) -> Any:
        value = self._overrides[name]
        return getattr(self.model, model_name, default) if value is None else value

    def _init_callback(self) -> None:
        model: EPR = self.model  # type: ignore[assignment]
        self.bonus_coef = float(self._setting("bonus_coef", "bonus_coef", 0.0))
        self.ridge = float(self._setting("ridge", "bonus_ridge", 1.0))
        self.refresh_interval = int(self._setting("refresh_interval", "bonus_refresh_interval", 1000))
        self.sigma_mode = str(self._setting("sigma_mode", "bonus_sigma_mode", "rebuild"))
        self.decay = float(self._setting("decay", "bonus_decay", 0.999))
        self.rebuild_samples = int(self._setting("rebuild_samples", "bonus_rebuild_samples", 10_000))
        self.schedule = self._setting("schedule", "bonus_schedule", "constant")
        check_bonus_arguments(
            ridge=self.ridge,
            bonus_coef=self.bonus_coef,
            refresh_interval=self.refresh_interval,
            sigma_mode=self.sigma_mode,
            decay=self.decay,
            rebuild_samples=self.rebuild_samples,
            schedule=self.schedule,
        )
        pessimistic = bool(getattr(model, "_offline", False)) if self.pessimistic is None else self.pessimistic
        self.sign = -1.0 if pessimistic else 1.0
        if self.bonus_coef == 0.0:
            # Nothing to add: no Sigma is built
            self.bonus = None
            model.reward_bonus = None
            model.value_penalty = None
            model.bonus_coef_value = 0.0
            return
        self.bonus = EllipticalBonus(model.n_random_features, self.ridge, self.solve_dtype, model.device)
        self._last_refresh = None
        model.reward_bonus = self._reward_bonus
        # LCB: Q^ = Q - beta b at every action the target and the actor read (see EPR.train)
        model.value_penalty = self._value_penalty if pessimistic else None
        self._update_beta()

    def _update_beta(self) -> None:
        progress = float(getattr(self.model, "_current_progress_remaining", 1.0))
        if callable(self.schedule):
            factor = float(self.schedule(progress))
        elif self.schedule == "linear":
            factor = progress
        else:
            factor = 1.0
        self.beta = self.bonus_coef * factor
        self.model.bonus_coef_value = self.sign * self.beta  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ Sigma
    def _phi_of_samples(self, samples: Any) -> th.Tensor:
        policy: Any = self.model.policy
        history = policy.history_features(samples.observations, samples.history_actions, samples.history_mask)
        return policy.phi(policy.embed_history(history, samples.actions, target=True))

    @th.no_grad()
    def rebuild(self, chunk_size: int = 4096) -> None:
        """Sigma from the replay buffer with the current target f (every stored step if there are at most M)."""
        assert self.bonus is not None
        buffer: Any = self.model.replay_buffer  # type: ignore[attr-defined]
        positions = buffer._valid_positions()
        n_envs = buffer.n_envs
        n_stored = len(positions) * n_envs
        if n_stored == 0:
            raise RuntimeError("Cannot build Sigma from an empty replay buffer")
        if n_stored <= self.rebuild_samples:
            batch_inds = np.repeat(positions, n_envs)
            env_inds = np.tile(np.arange(n_envs), len(positions))
            weight = 1.0
        else:
            batch_inds = positions[np.random.randint(0, len(positions), size=self.rebuild_samples)]
            env_inds = np.random.randint(0, n_envs, size=self.rebuild_samples)
            weight = n_stored / self.rebuild_samples
        vec_normalize = getattr(self.model, "_vec_normalize_env", None)
        was_training = self.model.policy.training
        self.model.policy.set_training_mode(False)
        chunks = []
        for start in range(0, len(batch_inds), chunk_size):
            stop = start + chunk_size
            samples = buffer._get_samples(batch_inds[start:stop], env=vec_normalize, env_indices=env_inds[start:stop])
            chunks.append(self._phi_of_samples(samples))
        self.model.policy.set_training_mode(was_training)
        self.bonus.rebuild(chunks, weight=weight)
        self.n_rebuilds += 1

    def refresh(self) -> None:
        """Rebuild Sigma (``"rebuild"``) or refactor the decayed Sigma (``"decay"``; rebuilt if still empty)."""
        assert self.bonus is not None
        if self.sigma_mode == "rebuild" or self.bonus.count == 0.0:
            self.rebuild()
        else:
            self.bonus.refresh()
        self._last_refresh = int(self.model._n_updates)

    def current_interval(self) -> int:
        """
        Updates until the next refresh: min(K, u), u being the update count at the last refresh (at least 1).

        f moves fastest at the start of training, so Sigma is refreshed after 1, 2, 4, 8, ... updates until the
        interval reaches K (about log2(K) extra rebuilds, the first ones on a small buffer); a run resumed from a
        trained model (u >= K) uses K at once.
        """
        return max(1, min(self.refresh_interval, int(self._last_refresh or 0)))

    def _reward_bonus(self, phi: th.Tensor) -> th.Tensor:
        """The hook EPR.train() calls with phi(x_t, a_t) of the replayed batch (target f)."""
        assert self.bonus is not None
        if self._last_refresh is None:
            self.refresh()
        if self.sigma_mode == "decay":
            # Sigma accumulates the replayed batches; the factor is refreshed every K updates (in _on_step)
            self.bonus.add(phi, decay=self.decay)
        return self.bonus(phi)

    def _value_penalty(self, phi: th.Tensor) -> th.Tensor:
        """The hook EPR.train() calls under the LCB with phi at the target's and the actor's actions (differentiable)."""
        assert self.bonus is not None
        if self._last_refresh is None:
            self.refresh()
        return self.bonus(phi, differentiable=True)

    def bonus_of(self, phi: th.Tensor) -> th.Tensor:
        """b(phi) with the current factor (no accumulation), e.g. for evaluation or an offline OOD penalty."""
        assert self.bonus is not None
        if self._last_refresh is None:
            self.refresh()
        return self.bonus(phi)

    # ------------------------------------------------------------------ events
    def _on_step(self) -> bool:
        if self.bonus is None:
            return True
        self._update_beta()
        if self._last_refresh is not None and self.model._n_updates - self._last_refresh >= self.current_interval():
            self.refresh()
        return True

    def _on_training_end(self) -> None:
        # Leave the model as it was: no bonus outside of a run with this callback
        self.model.reward_bonus = None  # type: ignore[attr-defined]
        self.model.value_penalty = None  # type: ignore[attr-defined]
        self.model.bonus_coef_value = 0.0  # type: ignore[attr-defined]


def find_bonus_callback(callback: Any) -> OptimismBonusCallback | None:
    """The OptimismBonusCallback in ``callback`` (a callback, a list of them or a CallbackList), or None."""
    if isinstance(callback, OptimismBonusCallback):
        return callback
    children = callback if isinstance(callback, list | tuple) else getattr(callback, "callbacks", None)
    if children is None:
        return None
    for child in children:
        found = find_bonus_callback(child)
        if found is not None:
            return found
    return None
