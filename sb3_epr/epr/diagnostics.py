"""
Diagnostics of EPR's learning: what to look at when a run is unstable or learns slowly.

All of them are read-only: no parameter moves, and the random generators that training uses (torch's and
numpy's global ones) are restored afterwards, so a run with diagnostics trains exactly as one without.

- :func:`effective_rank`: the exponential of the entropy of a matrix's normalised singular values (1 for rank
  one, ``min(B, n)`` for a flat spectrum); on a batch of phi it tells whether the random features collapse.
- :func:`gradient_norm`: the norm of one loss's gradient with respect to a group of parameters (for f, the TD loss
  and eq. 18 apart).
- :func:`q_bias`: the critic's Q(x_t, a_t) against the discounted return actually obtained from (x_t, a_t), on
  deterministic evaluation episodes (the overestimation check of TD3 and REDQ).
- :func:`batch_diagnostics`: eq. 18's terms and accuracy, ranks, gradient norms into f and the heads' gap on one
  batch (what :meth:`sb3_epr.EPR.diagnose` returns).
- :class:`DiagnosticsCallback`: :func:`q_bias`, and the batch diagnostics of :meth:`sb3_epr.EPR.diagnose`,
  every ``eval_freq`` steps, logged as ``diagnostics/<name>`` and appended to a JSON-lines file.

:meth:`sb3_epr.EPR.train` also logs the batch diagnostics as ``train/<name>`` every ``diagnostics_interval``
gradient steps when ``verbose >= 1``.
"""

import json
import math
import pathlib
import random
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol, cast

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from sb3_epr.common.history import HistoryState
from sb3_epr.epr.losses import energy_contrastive_loss, energy_terms, scale_gradient, soft_q_loss
from sb3_epr.epr.policies import EPRPolicy


class DiagnosedModel(Protocol):
    """What :func:`q_bias` and :class:`DiagnosticsCallback` read of the model (EPR implements it)."""

    @property
    def policy(self) -> EPRPolicy: ...

    @property
    def gamma(self) -> float: ...

    @property
    def device(self) -> th.device: ...

    @property
    def updates_begun(self) -> bool: ...

    def predict(
        self, observation: Any, state: Any = None, episode_start: np.ndarray | None = None, deterministic: bool = False
    ) -> tuple[np.ndarray, HistoryState]: ...

    def diagnose(self) -> dict[str, float]: ...


def effective_rank(matrix: th.Tensor) -> float:
    """
    exp(H(p)) with p the singular values of ``matrix`` divided by their sum (Roy and Vetterli, 2007).

    :param matrix: ``(B, n)``
    :return: the effective rank, between 1 and ``min(B, n)`` (0 for a zero matrix)
    """
    singular_values = th.linalg.svdvals(matrix.detach().double())
    total = singular_values.sum()
    if total <= 0:
        return 0.0
    p = singular_values / total
    entropy = -(p * th.log(p.clamp_min(1e-30))).sum()
    return float(th.exp(entropy))


def gradient_norm(loss: th.Tensor, parameters: Iterable[th.Tensor], retain_graph: bool = False) -> float:
    """
    The L2 norm of d loss / d parameters over all of them, without touching their ``.grad``.

    :param loss: a scalar
    :param parameters: the parameters (those that ``loss`` does not reach count as zero)
    :param retain_graph: keep the graph for another gradient of the same forward pass
    """
    parameters = [p for p in parameters if p.requires_grad]
    grads = th.autograd.grad(loss, parameters, retain_graph=retain_graph, allow_unused=True)
    squares = [g.pow(2).sum() for g in grads if g is not None]
    return float(th.stack(squares).sum().sqrt()) if squares else 0.0


@contextmanager
def preserved_rng(device: th.device) -> Iterator[None]:
    """Restore torch's (CPU and ``device``'s), numpy's and Python's global random states on exit."""
    devices = [device.index or 0] if device.type == "cuda" else []
    numpy_state, python_state = np.random.get_state(), random.getstate()
    with th.random.fork_rng(devices=devices):
        try:
            yield
        finally:
            np.random.set_state(numpy_state)
            random.setstate(python_state)


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k r_{t+k} for every step of one episode."""
    returns = np.zeros(len(rewards), dtype=np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + gamma * running
        returns[t] = running
    return returns


def q_bias(model: DiagnosedModel, env: VecEnv, n_episodes: int, gamma: float | None = None) -> dict[str, float]:
    """
    Q(x_t, a_t) (the min over the critic heads, as the TD target reads it) against the discounted return G_t
    obtained from there, over ``n_episodes`` deterministic episodes of ``env``.

    An episode cut by its time limit gives no G_t for its last steps, so only the steps at least
    ``H = log(0.01) / log(gamma)`` steps before the cut count (the missing tail weighs less than 1%); a terminated
    episode counts whole. With a reward-normalising VecNormalize, pass an env whose rewards are on the
    critic's scale.

    :param model: an EPR model (``predict`` with the window state, ``policy.q_values``, ``gamma``)
    :param env: a VecEnv with one env
    :param n_episodes: episodes to run
    :param gamma: the discount (default: the model's)
    :return: ``q_bias`` (mean Q - G over the counted steps), ``q_bias_start`` (at (x_0, a_0)), ``q_bias_relative``
        (``q_bias`` over the mean |G|), ``q_mean_eval`` and ``return_discounted_mean``
    """
    if env.num_envs != 1:
        raise ValueError(f"q_bias() needs a VecEnv with one env, got {env.num_envs}")
    gamma = float(model.gamma if gamma is None else gamma)
    horizon = math.ceil(math.log(0.01) / math.log(gamma)) if 0.0 < gamma < 1.0 else 0
    policy = model.policy
    gaps: list[np.ndarray] = []
    start_gaps: list[float] = []
    q_all: list[np.ndarray] = []
    g_all: list[np.ndarray] = []
    obs = env.reset()
    state, episode_start = None, np.ones(1, dtype=bool)
    q_values: list[float] = []
    rewards: list[float] = []
    while len(start_gaps) < n_episodes:
        action, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        with th.no_grad():
            last_actions = th.as_tensor(state.last_actions, device=policy.device, dtype=th.float32)
            q = policy.q_values(policy.window_tensors(state), last_actions).min(dim=1).values
        q_values.append(float(q[0]))
        obs, reward, done, infos = env.step(action)
        rewards.append(float(reward[0]))
        episode_start = done
        if done[0]:
            returns = discounted_returns(np.asarray(rewards), gamma)
            q_episode = np.asarray(q_values)
            truncated = bool(infos[0].get("TimeLimit.truncated", False))
            counted = len(rewards) - horizon if truncated else len(rewards)
            if counted > 0:
                gaps.append(q_episode[:counted] - returns[:counted])
                q_all.append(q_episode[:counted])
                g_all.append(returns[:counted])
                start_gaps.append(float(q_episode[0] - returns[0]))
            else:
                start_gaps.append(float("nan"))  # too short to tell: counted as an episode, not as a value
            q_values, rewards = [], []
    if not gaps:
        nan = float("nan")
        return dict(q_bias=nan, q_bias_start=nan, q_bias_relative=nan, q_mean_eval=nan, return_discounted_mean=nan)
    gap, returns_all = np.concatenate(gaps), np.concatenate(g_all)
    scale = float(np.mean(np.abs(returns_all)))
    return dict(
        q_bias=float(gap.mean()),
        q_bias_start=float(np.nanmean(start_gaps)),
        q_bias_relative=float(gap.mean() / scale) if scale > 0 else float("nan"),
        q_mean_eval=float(np.concatenate(q_all).mean()),
        return_discounted_mean=float(returns_all.mean()),
    )


def batch_diagnostics(
    policy: EPRPolicy,
    f_normalized: th.Tensor,
    g_positive: th.Tensor,
    g_negatives: th.Tensor,
    target_q: th.Tensor,
    ent_coef: th.Tensor,
    energy_lambda: float,
    normalization_coef: float,
    td_gradient_scale: float | None,
) -> dict[str, float]:
    """
    The diagnostics of one batch (what :meth:`sb3_epr.EPR.diagnose` returns):

    - ``contrastive_accuracy``: the share of rows whose own o_{t+1} has the highest energy f~^T g among eq. 18's
      negatives (chance is 1/m);
    - ``energy_positive`` and ``energy_log_partition_sq``: eq. 18's two terms apart, the mean positive energy
      f~^T g(o_{t+1}) + lambda and the mean squared log partition (before its weight alpha);
    - ``phi_effective_rank``: :func:`effective_rank` of the batch's phi(x_t, a_t) (its positive mean direction
      dominates it), ``phi_effective_rank_centered`` the same of phi minus its batch mean, and
      ``f_effective_rank`` that of f~;
    - ``f_grad_norm_td`` and ``f_grad_norm_representation``: the norms of the gradients that the TD loss and
      eq. 18 send into f (the TD one after ``critic_encoder_grad_scale``, and 0 when it sends none);
    - ``q_mean``, ``q_target_mean`` and ``q_head_gap``: the mean Q(x_t, a_t) of the heads, the mean TD target (no
      bonus) and the mean |Q_1 - Q_2| between the first two heads;
    - ``q_min_gap``: the mean of (mean over heads of Q_j) - min_j Q_j, how far the clipped minimum of the TD target
      and of the actor's loss sits below the heads' mean, for any number of heads (|Q_1 - Q_2| / 2 with two);
    - ``ent_coef``: SAC's entropy coefficient alpha_ent.

    With an f per head, the accuracy is over every head and the ranks are those of the first head.

    :param policy: the model's policy
    :param f_normalized: f~(x_t, a_t) from the online f, with its graph
    :param g_positive: g(o_{t+1}) of each row
    :param g_negatives: g(o_i) of eq. 18's negatives
    :param target_q: the TD target y (no bonus)
    :param ent_coef: alpha_ent
    :param energy_lambda: lambda
    :param normalization_coef: alpha of eq. 18
    :param td_gradient_scale: the factor on the TD gradient into f (None: the TD loss does not train f)
    """
    positive, log_partition, energies = energy_terms(f_normalized, g_positive, g_negatives, energy_lambda)
    loss = energy_contrastive_loss(f_normalized, g_positive, g_negatives, energy_lambda, normalization_coef)
    phi = policy.random_features(scale_gradient(f_normalized, 1.0 if td_gradient_scale is None else td_gradient_scale))
    q = policy.critic(phi)
    f_parameters = list(policy.history_encoder.parameters())
    rows = th.arange(len(energies), device=energies.device)  # row i's own o_{t+1} is negative i
    if energies.dim() == 3:  # an f per head
        rows = rows.unsqueeze(1)
        phi, f_normalized = phi[:, 0], f_normalized[:, 0]
    values = {
        "contrastive_accuracy": float((energies.argmax(dim=-1) == rows).float().mean()),
        "energy_positive": float(positive.detach().mean()),
        "energy_log_partition_sq": float(log_partition.detach().pow(2).mean()),
        "phi_effective_rank": effective_rank(phi),
        "phi_effective_rank_centered": effective_rank(phi - phi.mean(dim=0, keepdim=True)),
        "f_effective_rank": effective_rank(f_normalized),
        "f_grad_norm_representation": gradient_norm(loss, f_parameters, retain_graph=True),
        "f_grad_norm_td": 0.0,
        "q_mean": float(q.detach().mean()),
        "q_target_mean": float(target_q.mean()),
        "q_head_gap": float((q[:, 0] - q[:, 1]).detach().abs().mean()) if q.shape[1] > 1 else 0.0,
        "q_min_gap": float((q.mean(dim=1) - q.min(dim=1).values).detach().mean()),
        "ent_coef": float(ent_coef.reshape(-1)[0]),
    }
    if td_gradient_scale is not None:
        values["f_grad_norm_td"] = gradient_norm(soft_q_loss(q, target_q), f_parameters)
    return values


class DiagnosticsCallback(BaseCallback):
    """
    Every ``eval_freq`` env steps (after the warm-up): :func:`q_bias` on ``n_eval_episodes`` deterministic episodes
    of its own evaluation env, and :meth:`sb3_epr.EPR.diagnose` on a batch from the buffer. Each value is logged as
    ``diagnostics/<name>`` and, with ``log_path``, appended to ``<log_path>/diagnostics.jsonl`` as one JSON object
    per evaluation (with ``timesteps``). Training itself is unchanged (see the module's docstring).

    It is usable from an rl-zoo3 config, e.g.
    ``callback: [{sb3_epr.epr.diagnostics.DiagnosticsCallback: {env_id: HopperNoVel-v5, eval_freq: 5000}}]``.

    :param env_id: the evaluation env, an env id (made with SB3's ``make_vec_env``)
    :param eval_freq: env steps between two diagnostics
    :param n_eval_episodes: episodes of each Q-bias estimate
    :param log_path: folder of ``diagnostics.jsonl`` (None: log only)
    :param seed: the evaluation env's seed
    :param verbose: 1 prints each record
    """

    def __init__(
        self,
        env_id: str,
        eval_freq: int = 5000,
        n_eval_episodes: int = 5,
        log_path: str | None = None,
        seed: int = 12345,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if int(eval_freq) < 1 or int(n_eval_episodes) < 1:
            raise ValueError(f"eval_freq and n_eval_episodes must be >= 1, got {eval_freq} and {n_eval_episodes}")
        self.env_id = env_id
        self.eval_freq = int(eval_freq)
        self.n_eval_episodes = int(n_eval_episodes)
        self.log_path = None if log_path is None else pathlib.Path(log_path)
        self.seed = seed
        self.records: list[dict[str, float]] = []
        self.eval_env: VecEnv | None = None

    def _init_callback(self) -> None:
        import sb3_epr.wrappers  # noqa: F401  (registers the package's env ids)

        self.eval_env = make_vec_env(self.env_id, n_envs=1, seed=self.seed)
        if self.log_path is not None:
            self.log_path.mkdir(parents=True, exist_ok=True)

    @property
    def diagnosed(self) -> DiagnosedModel:
        return cast(DiagnosedModel, self.model)

    def _on_step(self) -> bool:
        model = self.diagnosed
        if self.n_calls % self.eval_freq != 0 or not model.updates_begun:
            return True
        assert self.eval_env is not None
        with preserved_rng(model.device):
            record: dict[str, float] = {"timesteps": float(self.num_timesteps)}
            record.update(q_bias(model, self.eval_env, self.n_eval_episodes))
            record.update(model.diagnose())
        self.records.append(record)
        for name, value in record.items():
            if name != "timesteps":
                self.logger.record(f"diagnostics/{name}", value)
        if self.log_path is not None:
            with open(self.log_path / "diagnostics.jsonl", "a") as file:
                file.write(json.dumps(record) + "\n")
        if self.verbose >= 1:
            print(f"diagnostics at {self.num_timesteps}: " + ", ".join(f"{k}={v:.4g}" for k, v in record.items()))
        return True

    def _on_training_end(self) -> None:
        if self.eval_env is not None:
            self.eval_env.close()
