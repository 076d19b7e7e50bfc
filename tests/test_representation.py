"""Eq. 18 against a hand-computed float64 reference, phi (eq. 9), the critic heads, and a toy contrastive problem."""

import math

import numpy as np
import torch as th

from sb3_epr.epr.losses import energy_contrastive_loss
from sb3_epr.epr.policies import RandomFeatureCritic, random_features


def reference_loss(f, g_pos, g_neg, lam, alpha):
    """Eq. 18 written out with python loops in float64 (mean over negatives, as documented)."""
    total = 0.0
    for i in range(f.shape[0]):
        fi = f[i] / np.linalg.norm(f[i])
        positive = float(np.dot(fi, g_pos[i])) + lam
        exps = [math.exp(float(np.dot(fi, g_neg[j])) + lam) for j in range(g_neg.shape[0])]
        log_partition = math.log(sum(exps) / len(exps))
        total += -positive + alpha * log_partition**2
    return total / f.shape[0]


def test_representation_loss_matches_float64_reference():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(5, 4))
    g_pos = rng.normal(size=(5, 4))
    g_neg = np.concatenate([g_pos, rng.normal(size=(3, 4))])
    for lam, alpha in [(0.0, 1.0), (-0.5, 0.3), (0.7, 2.0)]:
        f_t = th.nn.functional.normalize(th.tensor(f), dim=1)
        ours = energy_contrastive_loss(f_t, th.tensor(g_pos), th.tensor(g_neg), lam, alpha)
        assert ours.dtype == th.float64
        assert abs(ours.item() - reference_loss(f, g_pos, g_neg, lam, alpha)) < 1e-10


def test_random_features_match_reference_and_stay_finite():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(6, 8))
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    omega = rng.normal(size=(32, 8))
    lam = 0.3
    expected = np.exp((lam - 0.5) * (f**2).sum(1, keepdims=True) + f @ omega.T) / math.sqrt(32)
    ours = random_features(th.tensor(f), th.tensor(omega), lam).numpy()
    np.testing.assert_allclose(ours, expected, rtol=1e-12)
    # huge inputs never overflow float32
    big = th.full((2, 8), 1e4, dtype=th.float32)
    assert th.isfinite(random_features(big, th.tensor(omega, dtype=th.float32), lam)).all()


def test_random_features_estimate_the_softmax_kernel():
    """phi(f)^T psi(g) estimates exp(f^T g) (appendix B) when n is large."""
    gen = th.Generator().manual_seed(0)
    d, n = 4, 200_000
    f = th.nn.functional.normalize(th.randn(3, d, generator=gen, dtype=th.float64), dim=1) * 0.5
    g = th.randn(3, d, generator=gen, dtype=th.float64) * 0.3
    omega = th.randn(n, d, generator=gen, dtype=th.float64)
    # the kernel's features: exp(omega^T f - ||f||^2/2)/sqrt(n) and exp(omega^T g - ||g||^2/2)/sqrt(n)
    phi = th.exp(f @ omega.T - 0.5 * (f**2).sum(1, keepdim=True)) / math.sqrt(n)
    psi = th.exp(g @ omega.T - 0.5 * (g**2).sum(1, keepdim=True)) / math.sqrt(n)
    estimate = (phi * psi).sum(1)
    exact = th.exp((f * g).sum(1))
    assert th.allclose(estimate, exact, rtol=0.03)
    # and our phi differs from that one only by the constant exp(lambda - 1/2) at unit norm
    unit = th.nn.functional.normalize(f, dim=1)
    ratio = random_features(unit, omega, 0.2) / (th.exp(unit @ omega.T - 0.5) / math.sqrt(n))
    assert th.allclose(ratio, th.full_like(ratio, math.exp(0.2)))


def test_critic_heads_are_linear_plus_small_mlp():
    th.manual_seed(0)
    critic = RandomFeatureCritic(n_features=6, hidden_dim=5, n_critics=2)
    phi = th.rand(4, 6)
    q = critic(phi)
    assert q.shape == (4, 2)
    for j in range(2):
        w1, b1 = critic.linear.weight[j], critic.linear.bias[j]
        w3 = critic.hidden.weight[j * 5:(j + 1) * 5]
        b3 = critic.hidden.bias[j * 5:(j + 1) * 5]
        expected = phi @ w1 + b1 + th.relu(phi @ w3.T + b3) @ critic.out_weight[j]
        assert th.allclose(q[:, j], expected, atol=1e-6)


def test_loss_drives_positive_score_above_negatives():
    """Toy problem: o' = tanh(W [x, a]) exactly. After training, f~(x,a)^T g(o') beats the other o_i."""
    th.manual_seed(0)
    x_dim, a_dim, o_dim, d = 4, 2, 3, 16
    true_map = th.randn(x_dim + a_dim, o_dim)
    f_net = th.nn.Sequential(th.nn.Linear(x_dim + a_dim, 64), th.nn.ReLU(), th.nn.Linear(64, d))
    g_net = th.nn.Sequential(th.nn.Linear(o_dim, 64), th.nn.ReLU(), th.nn.Linear(64, d))
    optimizer = th.optim.Adam([*f_net.parameters(), *g_net.parameters()], lr=3e-3)

    def batch(n):
        xa = th.randn(n, x_dim + a_dim)
        return xa, th.tanh(xa @ true_map)

    def score_gap():
        with th.no_grad():
            xa, o = batch(256)
            scores = th.nn.functional.normalize(f_net(xa), dim=1) @ g_net(o).T
            pos = scores.diag()
            neg = (scores.sum(1) - pos) / (scores.shape[1] - 1)
            return (pos - neg).mean().item(), (pos > neg).float().mean().item()

    gap_before, _ = score_gap()
    for _ in range(400):
        xa, o = batch(128)
        g = g_net(o)
        loss = energy_contrastive_loss(th.nn.functional.normalize(f_net(xa), dim=1), g, g, 0.0, 1.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    gap_after, fraction = score_gap()
    assert gap_after > gap_before + 1.0
    assert fraction > 0.95
