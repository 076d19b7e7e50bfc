"""
The losses of EPR's gradient step, each equation in one function (the networks are in :mod:`sb3_epr.epr.policies`).

- eq. 18, the energy-based contrastive loss of f and g     -> :func:`energy_contrastive_loss` (its parts:
  :func:`energy_terms`)
- SAC's soft TD target y                                   -> :func:`soft_td_target`
- the critic's TD loss on the random features phi          -> :func:`soft_q_loss`
- SAC's actor loss                                         -> :func:`soft_actor_loss`
- the scaled TD gradient into f (``critic_encoder_grad_scale``) -> :func:`scale_gradient`
"""

import math

import torch as th
from torch.nn import functional as F


def energy_contrastive_loss(
    f_normalized: th.Tensor,
    g_positive: th.Tensor,
    g_negatives: th.Tensor,
    energy_lambda: float,
    normalization_coef: float,
) -> th.Tensor:
    r"""
    The energy-based contrastive loss of eq. 18, averaged over the batch:

    .. math::
        \ell = \widehat{\mathbb{E}}\Big[-\big(\tilde f(x_t,a_t)^\top g(o_{t+1}) + \lambda\big)
               + \alpha \Big(\log \tfrac{1}{m}\sum_{i=1}^m \exp\big(\tilde f(x_t,a_t)^\top g(o_i) + \lambda\big)\Big)^2\Big]

    We use the **mean** over the m negatives (eq. 16) rather than eq. 18's plain sum, so that the normalisation
    target log E_o[exp(energy)] = 0 of eq. 7 does not move with m. The positive term is the energy
    f~^T g + lambda (eq. 18 prints ``+ lambda`` after the minus sign; as a constant it does not change the
    gradients). All B x m scores come from one matmul.

    :param f_normalized: f~(x_t, a_t), shape ``(B, d)``, unit norm; or ``(B, K, d)`` with an f per critic head,
        whose K losses are summed (each f gets the gradient of its own eq. 18)
    :param g_positive: g(o_{t+1}) of each row, shape ``(B, d)``
    :param g_negatives: g(o_i) of the m negatives o_i ~ p(o), shape ``(m, d)`` (the batch's next observations,
        optionally with extra observations from the buffer)
    :param energy_lambda: lambda of eq. 6
    :param normalization_coef: alpha, the weight of the normalisation term
    :return: the scalar loss
    """
    positive_energy, log_partition, _ = energy_terms(f_normalized, g_positive, g_negatives, energy_lambda)
    loss = -positive_energy + normalization_coef * log_partition.pow(2)
    return loss.mean() if loss.dim() == 1 else loss.mean(dim=0).sum()


def energy_terms(
    f_normalized: th.Tensor, g_positive: th.Tensor, g_negatives: th.Tensor, energy_lambda: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    r"""
    The parts of eq. 18 for each row: the positive energy :math:`\tilde f^\top g(o_{t+1}) + \lambda`, the log
    partition :math:`\log \tfrac1m \sum_i \exp(\tilde f^\top g(o_i) + \lambda)` and the ``(B, m)`` energies
    against every negative.

    :param f_normalized: f~(x_t, a_t), ``(B, d)`` (or ``(B, K, d)``: an f per critic head)
    :param g_positive: g(o_{t+1}), ``(B, d)``
    :param g_negatives: g(o_i) of the m negatives, ``(m, d)``
    :param energy_lambda: lambda
    :return: positive energies ``(B,)``, log partitions ``(B,)``, energies ``(B, m)`` (``(B, K)``, ``(B, K)`` and
        ``(B, K, m)`` with an f per head)
    """
    if f_normalized.dim() == 3:
        g_positive = g_positive.unsqueeze(1)
    positive_energy = (f_normalized * g_positive).sum(dim=-1) + energy_lambda
    energies = f_normalized @ g_negatives.T + energy_lambda  # (B, m)
    log_partition = th.logsumexp(energies, dim=-1) - math.log(g_negatives.shape[0])
    return positive_energy, log_partition, energies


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
