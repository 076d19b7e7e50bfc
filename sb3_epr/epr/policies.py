"""
EPR's policy: the encoders f and g, the random features phi, the random-feature critic and the SAC actor.

The networks of the paper's terms live here (the losses on them in :mod:`sb3_epr.epr.losses`):

- f(x_t, a_t) and its normalisation f~ = f / ||f||          -> :meth:`EPRPolicy.embed_history`
- g(o_{t+1})                                                -> :meth:`EPRPolicy.embed_observation`
- eq. 18, the energy-based contrastive loss                 -> :func:`sb3_epr.epr.losses.energy_contrastive_loss`
- omega_i ~ N(0, s^2 I_d), i = 1..n (the paper's s = 1)     -> ``EPRPolicy.random_directions``
- eq. 9, phi(x, a)                                          -> :func:`random_features`
- Q(x, a) = w1^T phi + w2^T sigma(W3^T phi), twin heads     -> :class:`RandomFeatureCritic`
- the SAC tanh-Gaussian actor pi(a | x)                     -> ``EPRPolicy.actor`` (SB3's SAC ``Actor``)
"""

import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, maybe_transpose, preprocess_obs
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
    create_mlp,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import is_vectorized_observation
from stable_baselines3.sac.policies import Actor
from torch import nn
from torch.nn import functional as F

from sb3_epr.common.history import HistoryState, HistoryWindow
from sb3_epr.common.history_encoders import (
    SEQUENCE_ENCODER_NAMES,
    WindowEmbedding,
    flat_window_size,
    make_sequence_encoder,
)
from sb3_epr.common.torch_layers import check_image_size

DEFAULT_NET_ARCH: dict[str, list[int]] = {"pi": [256, 256], "f": [256, 256], "g": [256, 256], "qf": [128]}


def random_features(f_normalized: th.Tensor, random_directions: th.Tensor, energy_lambda: float) -> th.Tensor:
    r"""
    The random features phi of eq. 9, scaled by 1/sqrt(n) so that phi^T psi estimates the kernel:

    .. math::
        \phi_i(x, a) = \tfrac{1}{\sqrt n}\exp\big((\lambda - \tfrac12)\|\tilde f\|^2 + \omega_i^\top \tilde f\big)

    It is computed in log space: the exponent is formed first, then exponentiated once; it is clamped at 80
    (exp(80) ~ 5e34) so nothing overflows even in float32. With the unit-norm f~ of eq. 18 the exponent is
    bounded by ||omega_i|| + |lambda - 1/2| anyway.

    :param f_normalized: f~(x, a), ``(B, d)`` (or ``(B, K, d)``: an f per critic head)
    :param random_directions: omega, ``(n, d)``, drawn once from N(0, s^2 I_d) and never trained
    :param energy_lambda: lambda
    :return: phi, ``(B, n)`` (or ``(B, K, n)``)
    """
    n_features = random_directions.shape[0]
    log_phi = (
        (energy_lambda - 0.5) * f_normalized.pow(2).sum(dim=-1, keepdim=True)
        + f_normalized @ random_directions.T
        - 0.5 * math.log(n_features)
    )
    return th.exp(th.clamp(log_phi, max=80.0))


class RandomFeatureCritic(nn.Module):
    r"""
    ``n_critics`` heads on the random features: :math:`Q_j(x,a) = w_{1,j}^\top\phi + w_{2,j}^\top\sigma(W_{3,j}^\top\phi)`.

    All heads are evaluated with two matmuls (their W3 are stacked).

    :param n_features: n, the number of random features
    :param hidden_dim: the width of W3 (the paper's critic size (1024, 1) means hidden_dim=1024)
    :param n_critics: number of heads (2 for clipped double Q, as in SAC)
    :param activation_fn: sigma
    :param layer_norm: normalise each head's W3^T phi over its ``hidden_dim`` units (LayerNorm with a per-head
        scale and shift) before sigma: ``sigma(LN_j(W3_j^T phi))``
    """

    def __init__(
        self,
        n_features: int,
        hidden_dim: int,
        n_critics: int = 2,
        activation_fn: type[nn.Module] = nn.ReLU,
        layer_norm: bool = False,
    ):
        super().__init__()
        self.n_critics = n_critics
        self.hidden_dim = hidden_dim
        self.linear = nn.Linear(n_features, n_critics)  # w1 (with a bias) of every head
        self.hidden = nn.Linear(n_features, n_critics * hidden_dim)  # W3 of every head
        self.activation = activation_fn()
        self.out_weight = nn.Parameter(th.empty(n_critics, hidden_dim))  # w2 of every head
        nn.init.uniform_(self.out_weight, -1.0 / math.sqrt(hidden_dim), 1.0 / math.sqrt(hidden_dim))
        self.layer_norm = layer_norm
        if layer_norm:  # created after the other parameters: the default heads draw the same initial weights
            self.norm_scale = nn.Parameter(th.ones(n_critics, hidden_dim))
            self.norm_shift = nn.Parameter(th.zeros(n_critics, hidden_dim))

    def forward(self, phi: th.Tensor) -> th.Tensor:
        """
        :param phi: ``(B, n)`` shared by the heads, or ``(B, n_critics, n)``: head j reads ``phi[:, j]`` (an f per head)
        :return: Q of every head, ``(B, n_critics)``
        """
        if phi.dim() == 3:  # one phi per head: the same weights, applied head by head
            n_features = phi.shape[-1]
            w3 = self.hidden.weight.view(self.n_critics, self.hidden_dim, n_features)
            pre_activation = th.einsum("bjn,jhn->bjh", phi, w3) + self.hidden.bias.view(self.n_critics, self.hidden_dim)
            linear = th.einsum("bjn,jn->bj", phi, self.linear.weight) + self.linear.bias
        else:
            pre_activation = self.hidden(phi).view(-1, self.n_critics, self.hidden_dim)
            linear = self.linear(phi)
        if self.layer_norm:
            normalized = F.layer_norm(pre_activation, (self.hidden_dim,))
            pre_activation = normalized * self.norm_scale + self.norm_shift
        hidden = self.activation(pre_activation)
        return linear + (hidden * self.out_weight).sum(dim=2)


class EncoderPerHead(nn.Module):
    """
    K copies of f, one per critic head, each with its own weights: ``(B, *) -> (B, K, d)``. Head j's phi then comes
    from its own f_j, so the twin heads of clipped double Q disagree as SAC's independent critics do.

    :param encoders: the K encoders f_1..f_K
    """

    def __init__(self, encoders: list[nn.Module]):
        super().__init__()
        self.encoders = nn.ModuleList(encoders)

    def forward(self, inputs: th.Tensor) -> th.Tensor:
        return th.stack([encoder(inputs) for encoder in self.encoders], dim=1)


class HistoryActor(Actor):
    """
    SB3's SAC actor on the history window: its input is the window's features (see
    :meth:`EPRPolicy.history_features`), not an observation. Its ``predict`` refuses an input of another size
    with a message that says what to use: :meth:`EPRPolicy.predict` (or ``EPR.predict``) with the state, or
    :meth:`EPRPolicy.act_on_window` / ``EPRPolicy.forward`` as tensor functions (for ``torch.jit``, ONNX).
    It takes the arguments of SB3's ``Actor``.
    """

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict`` on window features of size ``features_dim``; anything else raises a ``ValueError``.

        :param observation: window features ``(features_dim,)`` or ``(n_envs, features_dim)``
        :param state: unused
        :param episode_start: unused
        :param deterministic: return the mean action
        """
        size = None if isinstance(observation, dict) else np.asarray(observation).shape[-1:]
        if size != (self.features_dim,):
            raise ValueError(
                f"model.actor acts on its input built from a history window (vectors of size {self.features_dim}, "
                "see EPRPolicy.actor_input), not on observations. "
                "Act on observations with model.predict(obs, state=state, episode_start=episode_start) "
                "(or model.policy.predict), which keeps the window; as tensor functions (torch.jit, ONNX export) "
                "use model.policy(obs_tensor) for a fresh window, or model.policy.act_on_window(observations, "
                "history_actions, history_mask) for a window of your own."
            )
        return super().predict(observation, state, episode_start, deterministic)


def _check_switch(name: str, value: Any) -> bool:
    """A True/False option of the policy, refused if it is anything else (such as 1 or "True" from a config)."""
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return value


def _as_hidden_dim(qf_arch: list[int] | int) -> int:
    if isinstance(qf_arch, int):
        return qf_arch
    if len(qf_arch) != 1:
        raise ValueError(f"net_arch['qf'] must hold one hidden width (Q = w1'phi + w2'sigma(W3'phi)), got {qf_arch}")
    return qf_arch[0]


class EPRPolicy(BasePolicy):
    """
    Policy of EPR: history encoder f, observation encoder g, fixed random directions omega, twin random-feature
    critic heads with target copies, and a SAC actor reading the history window.

    A per-step features extractor (flatten, NatureCNN or CombinedExtractor) is applied to every step of the window
    with shared weights; the window's input to f and to the actor is the concatenation of the step features, the
    L - 1 actions between them, and (for L > 1) the mask of the steps inside the episode.

    :param observation_space: Observation space
    :param action_space: Action space (Box)
    :param lr_schedule: Learning rate schedule of the actor and critic
    :param net_arch: widths, a dict with keys ``pi`` (actor), ``f``, ``g`` (encoders) and ``qf`` (the one hidden
        width of W3); missing keys take the defaults ``{pi: [256, 256], f: [256, 256], g: [256, 256], qf: [128]}``
    :param activation_fn: Activation function of the actor and the encoders (and sigma of the critic)
    :param history_length: L, number of observations in the window x_t
    :param embedding_dim: d, the size of f and g
    :param n_random_features: n, the number of random directions omega_i
    :param energy_lambda: lambda of the energy f^T (g + lambda f)
    :param critic_trains_encoder: if True the critic reads phi from the online f and its TD loss trains f too
        ("joint"); if False phi comes from the target copy of f, with gradients stopped (as in CTRL-SAC/SPEDE)
    :param model_learning_rate: learning rate of f, g (and the shared features extractor)
    :param use_sde: Whether to use generalized State Dependent Exploration
    :param log_std_init: Initial value for the log standard deviation
    :param use_expln: Use ``expln()`` instead of ``exp()`` for gSDE
    :param clip_mean: Clip the mean output when using gSDE
    :param features_extractor_class: per-step features extractor
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: Whether to divide images by 255
    :param optimizer_class: optimizer
    :param optimizer_kwargs: its keyword arguments
    :param n_critics: number of critic heads
    :param history_encoder: how f reads the window x_t: ``"mlp"`` (an MLP over the concatenated window, the
        default), ``"gru"`` or ``"transformer"`` (a sequence encoder over the L steps, each step the features of an
        observation and the action before it, then a_t and an MLP head of widths ``net_arch["f"]`` to d; see
        :mod:`sb3_epr.common.history_encoders`). The actor reads the concatenated window in every case (and, with
        ``actor_reads_encoding``, the sequence encoder's output too).
    :param history_encoder_kwargs: widths of the sequence encoder (``hidden_dim`` for ``"gru"``; ``model_dim``,
        ``n_heads``, ``n_layers``, ``ff_dim`` for ``"transformer"``)
    :param layer_norm: a LayerNorm after every hidden layer of f and g (before the activation, as DroQ and
        SimBa do) and in the critic heads (:class:`RandomFeatureCritic`); the actor is SAC's, unchanged
    :param encoder_per_head: give each of the ``n_critics`` heads its own f (:class:`EncoderPerHead`), each trained
        by its own eq. 18 and its head's TD loss; f~ and phi then have a head axis, ``(B, K, d)`` and ``(B, K, n)``.
        False: the heads share f and phi (only w1, W3, w2 differ), as in the paper. The policy's own default is
        False; ``EPR`` builds it with True (its tuned default) unless the elliptical bonus is on, which needs one phi
    :param actor_reads_encoding: the actor reads, beside the window, the sequence encoder's output on it (the
        action-free part of f, before a_t and f's head joins it; f_1's with ``encoder_per_head``), detached: f's
        predictive encoding reaches the actor, and the actor's loss does not train f. Needs ``history_encoder``
        ``"gru"`` or ``"transformer"``: the MLP f reads a_t with the window at its first layer, so it has no
        action-free part
    """

    actor: HistoryActor
    critic: RandomFeatureCritic
    critic_target: RandomFeatureCritic
    random_directions: th.Tensor
    model_optimizer: th.optim.Optimizer
    critic_optimizer: th.optim.Optimizer

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        history_length: int = 1,
        embedding_dim: int = 64,
        n_random_features: int = 256,
        energy_lambda: float = 0.0,
        critic_trains_encoder: bool = True,
        model_learning_rate: float | Schedule = 3e-4,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        history_encoder: str = "mlp",
        history_encoder_kwargs: dict[str, Any] | None = None,
        layer_norm: bool = False,
        encoder_per_head: bool = False,
        actor_reads_encoding: bool = False,
        random_feature_scale: float = 1.0,
    ):
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"EPR is for continuous control: the action space must be a gymnasium Box, got {action_space}")
        for name, value in (
            ("history_length", history_length),
            ("embedding_dim", embedding_dim),
            ("n_random_features", n_random_features),
            ("n_critics", n_critics),
        ):
            if int(value) < 1:
                raise ValueError(f"{name} must be a positive integer, got {value}")
        scale_is_number = isinstance(random_feature_scale, (int, float)) and not isinstance(random_feature_scale, bool)
        if not (scale_is_number and math.isfinite(random_feature_scale) and random_feature_scale > 0):
            raise ValueError(
                f"random_feature_scale must be a finite number > 0 (omega_i ~ N(0, s^2 I_d); the paper's s is 1), "
                f"got {random_feature_scale!r}"
            )
        if history_encoder not in SEQUENCE_ENCODER_NAMES:
            raise ValueError(f"history_encoder must be one of {list(SEQUENCE_ENCODER_NAMES)}, got {history_encoder!r}")
        if history_encoder == "mlp" and history_encoder_kwargs:
            raise ValueError(
                f"history_encoder_kwargs {history_encoder_kwargs} are for a sequence encoder (history_encoder='gru' or "
                "'transformer'); the MLP f takes its widths from net_arch['f']"
            )
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        arch = dict(DEFAULT_NET_ARCH)
        if net_arch is not None:
            if not isinstance(net_arch, dict):
                raise TypeError(f"net_arch must be a dict with keys among {sorted(DEFAULT_NET_ARCH)}, got {net_arch!r}")
            unknown = set(net_arch) - set(DEFAULT_NET_ARCH)
            if unknown:
                raise ValueError(f"Unknown net_arch keys {sorted(unknown)}; expected keys among {sorted(DEFAULT_NET_ARCH)}")
            arch.update(net_arch)
        for key, widths in arch.items():
            for width in [widths] if isinstance(widths, int) else widths:
                if int(width) < 1:
                    raise ValueError(f"net_arch['{key}'] widths must be positive, got {widths}")
        self.net_arch = arch
        self.activation_fn = activation_fn
        self.history_length = int(history_length)
        self.embedding_dim = int(embedding_dim)
        self.n_random_features = int(n_random_features)
        self.energy_lambda = float(energy_lambda)
        self.random_feature_scale = float(random_feature_scale)
        self.critic_trains_encoder = critic_trains_encoder
        self.model_learning_rate = model_learning_rate
        self.use_sde = use_sde
        self.log_std_init = log_std_init
        self.use_expln = use_expln
        self.clip_mean = clip_mean
        self.n_critics = n_critics
        self.history_encoder_arch = history_encoder
        self.history_encoder_kwargs = dict(history_encoder_kwargs or {})
        self.layer_norm = _check_switch("layer_norm", layer_norm)
        self.encoder_per_head = _check_switch("encoder_per_head", encoder_per_head)
        if _check_switch("actor_reads_encoding", actor_reads_encoding) and history_encoder == "mlp":
            raise ValueError(
                "actor_reads_encoding=True needs f with a sequence encoder (policy_kwargs history_encoder='gru' or "
                "'transformer'): the MLP f reads a_t with the window at its first layer, so it has no action-free "
                "encoding of the window for the actor to read"
            )
        self.actor_reads_encoding = actor_reads_encoding
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        action_dim = get_action_dim(self.action_space)
        # One per-step encoder, shared by f, g and the actor
        check_image_size(self.observation_space, self.features_extractor_class)
        self.features_extractor = self.make_features_extractor()
        self._extractor_has_params = any(True for _ in self.features_extractor.parameters())
        step_dim = self.features_extractor.features_dim
        length = self.history_length
        self.history_dim = flat_window_size(length, step_dim, action_dim)

        norms: list[type[nn.Module]] = [nn.LayerNorm] if self.layer_norm else []

        def mlp(in_dim: int, widths: list[int], out_dim: int) -> nn.Sequential:
            return nn.Sequential(*create_mlp(in_dim, out_dim, list(widths), self.activation_fn, post_linear_modules=norms))

        def make_f() -> nn.Module:
            if self.history_encoder_arch == "mlp":
                return mlp(self.history_dim + action_dim, self.net_arch["f"], self.embedding_dim)
            encoder = make_sequence_encoder(
                self.history_encoder_arch, step_dim + action_dim, length, **self.history_encoder_kwargs
            )
            head = mlp(encoder.features_dim + action_dim, self.net_arch["f"], self.embedding_dim)
            return WindowEmbedding(encoder, head, length, step_dim, action_dim)

        def make_encoder() -> nn.Module:
            return EncoderPerHead([make_f() for _ in range(self.n_critics)]) if self.encoder_per_head else make_f()

        self.history_encoder = make_encoder()  # f (or f_1..f_K)
        self.history_encoder_target = make_encoder()
        self.history_encoder_target.load_state_dict(self.history_encoder.state_dict())
        self.history_encoder_target.requires_grad_(False)
        self.observation_encoder = mlp(step_dim, self.net_arch["g"], self.embedding_dim)  # g
        # omega_i ~ N(0, s^2 I_d): fixed, saved in the state dict, never trained (seeded by the algorithm's seed)
        directions = th.randn(self.n_random_features, self.embedding_dim) * self.random_feature_scale
        self.register_buffer("random_directions", directions)

        hidden_dim = _as_hidden_dim(self.net_arch["qf"])
        critic_args = (self.n_random_features, hidden_dim, self.n_critics, self.activation_fn, self.layer_norm)
        self.critic = RandomFeatureCritic(*critic_args)
        self.critic_target = RandomFeatureCritic(*critic_args)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)

        encoding_dim = self.actor_encoder().encoding_dim if self.actor_reads_encoding else 0
        actor_input_dim = self.history_dim + encoding_dim
        actor_input_space = spaces.Box(-np.inf, np.inf, shape=(actor_input_dim,), dtype=np.float32)
        self.actor = HistoryActor(
            actor_input_space,
            self.action_space,  # type: ignore[arg-type]
            net_arch=list(self.net_arch["pi"]),
            features_extractor=FlattenExtractor(actor_input_space),
            features_dim=actor_input_dim,
            activation_fn=self.activation_fn,
            use_sde=self.use_sde,
            log_std_init=self.log_std_init,
            use_expln=self.use_expln,
            clip_mean=self.clip_mean,
            normalize_images=False,
        )

        model_lr = self.model_learning_rate(1.0) if callable(self.model_learning_rate) else self.model_learning_rate
        model_params = [
            *self.features_extractor.parameters(),
            *self.history_encoder.parameters(),
            *self.observation_encoder.parameters(),
        ]
        optimizer = self.optimizer_class
        self.model_optimizer = optimizer(model_params, lr=model_lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.critic_optimizer = optimizer(self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.actor.optimizer = optimizer(self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.critic_target.train(False)
        self.history_encoder_target.train(False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                history_length=self.history_length,
                embedding_dim=self.embedding_dim,
                n_random_features=self.n_random_features,
                energy_lambda=self.energy_lambda,
                critic_trains_encoder=self.critic_trains_encoder,
                model_learning_rate=self.model_learning_rate,
                use_sde=self.use_sde,
                log_std_init=self.log_std_init,
                use_expln=self.use_expln,
                clip_mean=self.clip_mean,
                lr_schedule=self._dummy_schedule,  # dummy lr schedule, not needed for loading policy alone
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
                n_critics=self.n_critics,
                history_encoder=self.history_encoder_arch,
                history_encoder_kwargs=self.history_encoder_kwargs,
                layer_norm=self.layer_norm,
                encoder_per_head=self.encoder_per_head,
                actor_reads_encoding=self.actor_reads_encoding,
                random_feature_scale=self.random_feature_scale,
            )
        )
        return data

    # ------------------------------------------------------------------ the paper's terms
    def step_features(self, observations: PyTorchObs) -> th.Tensor:
        """Per-step features of single observations ``(N, *obs_shape)`` -> ``(N, F)``."""
        return self.features_extractor(preprocess_obs(observations, self.observation_space, self.normalize_images))

    def history_features(
        self, observations: PyTorchObs, history_actions: th.Tensor, history_mask: th.Tensor
    ) -> th.Tensor:
        """
        The flat input that represents the window x_t, shared by f and the actor.

        :param observations: ``(B, L, *obs_shape)`` (a dict of such for Dict spaces)
        :param history_actions: ``(B, L - 1, action_dim)``
        :param history_mask: ``(B, L)``
        :return: ``(B, history_dim)``
        """
        batch, length = history_mask.shape
        if isinstance(observations, dict):
            flat_obs: PyTorchObs = {
                key: value.reshape(batch * length, *value.shape[2:]) for key, value in observations.items()
            }
        else:
            flat_obs = observations.reshape(batch * length, *observations.shape[2:])
        features = self.step_features(flat_obs).view(batch, length, -1) * history_mask.unsqueeze(-1)
        parts = [features.flatten(1), history_actions.flatten(1)]
        if length > 1:
            parts.append(history_mask)
        return th.cat(parts, dim=1)

    def embed_history(self, history: th.Tensor, actions: th.Tensor, target: bool = False) -> th.Tensor:
        """
        f~(x_t, a_t) = f / ||f||, ``(B, d)`` (``(B, K, d)`` with ``encoder_per_head``).

        :param history: the window's features from :meth:`history_features`
        :param actions: a_t, scaled to [-1, 1]
        :param target: read the slow target copy of f (Polyak, ``model_tau``)
        """
        encoder = self.history_encoder_target if target else self.history_encoder
        return F.normalize(encoder(th.cat([history, actions], dim=1)), dim=-1)

    def embed_observation(self, observations: PyTorchObs) -> th.Tensor:
        """g(o): ``(N, *obs_shape)`` -> ``(N, d)``."""
        return self.observation_encoder(self.step_features(observations))

    def random_features(self, f_normalized: th.Tensor) -> th.Tensor:
        """The random features of eq. 9 of an embedding f~, with this policy's omega and lambda."""
        return random_features(f_normalized, self.random_directions, self.energy_lambda)

    def phi(self, history: th.Tensor, actions: th.Tensor, target: bool = False) -> th.Tensor:
        """
        phi(x, a): eq. 9 on f~(x, a), the critic's and the bonus's input.

        :param history: the window's features from :meth:`history_features`
        :param actions: a, scaled to [-1, 1]
        :param target: from the slow target copy of f
        """
        return self.random_features(self.embed_history(history, actions, target=target))

    def q_values(
        self, history: th.Tensor, actions: th.Tensor, target_encoder: bool = False, target_critic: bool = False
    ) -> th.Tensor:
        """
        Q of every critic head, ``(B, n_critics)``.

        :param history: the window's features
        :param actions: a, scaled to [-1, 1]
        :param target_encoder: phi from the target copy of f
        :param target_critic: the target critic heads
        """
        critic = self.critic_target if target_critic else self.critic
        return critic(self.phi(history, actions, target=target_encoder))

    def actor_encoder(self) -> WindowEmbedding:
        """The f whose sequence encoder the actor reads with ``actor_reads_encoding`` (f_1 with an f per head)."""
        encoder = self.history_encoder
        if isinstance(encoder, EncoderPerHead):
            encoder = encoder.encoders[0]
        if not isinstance(encoder, WindowEmbedding):
            raise TypeError(f"f is {type(encoder).__name__}, which has no action-free encoding: use a sequence encoder")
        return encoder

    def actor_input(self, history: th.Tensor) -> th.Tensor:
        """
        The actor's input: the window x_t (a learned per-step encoder, such as a CNN, is trained by f, g and the
        critic only), and with ``actor_reads_encoding`` the sequence encoder's output on it, detached.
        """
        window = history.detach() if self._extractor_has_params else history
        if not self.actor_reads_encoding:
            return window
        with th.no_grad():  # detached: no graph is built for the encoder's pass (the actor's loss does not train f)
            encoding = self.actor_encoder().encode_history(history)
        return th.cat([window, encoding], dim=1)

    # ------------------------------------------------------------------ acting
    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """
        Scaled actions in [-1, 1] for observations, each on a fresh window that holds only that observation
        (what :meth:`predict` does with ``state=None``); a tensor function, for ``torch.jit`` or an ONNX export.

        :param obs: observations ``(B, *obs_shape)`` as tensors (a dict of such for Dict spaces), not preprocessed
        :param deterministic: return the mean action
        :return: ``(B, action_dim)``
        """

        def fresh(value: th.Tensor) -> th.Tensor:
            before = value.new_zeros((value.shape[0], self.history_length - 1, *value.shape[1:]))
            return th.cat([before, value.unsqueeze(1)], dim=1)

        window: PyTorchObs = {key: fresh(value) for key, value in obs.items()} if isinstance(obs, dict) else fresh(obs)
        reference = next(iter(obs.values())) if isinstance(obs, dict) else obs
        batch, action_dim = reference.shape[0], get_action_dim(self.action_space)
        actions = th.zeros((batch, self.history_length - 1, action_dim), device=reference.device)
        mask = th.zeros((batch, self.history_length), device=reference.device)
        mask[:, -1] = 1.0
        return self.act_on_window(window, actions, mask, deterministic)

    def act_on_window(
        self, observations: PyTorchObs, history_actions: th.Tensor, history_mask: th.Tensor, deterministic: bool = False
    ) -> th.Tensor:
        """
        Scaled actions in [-1, 1] for given windows, as tensors (the fields of a :class:`HistoryState`): a tensor
        function, for ``torch.jit`` or an ONNX export of the history-dependent policy.

        :param observations: ``(B, L, *obs_shape)`` (a dict of such for Dict spaces), not preprocessed
        :param history_actions: the scaled actions between them, ``(B, L - 1, action_dim)``
        :param history_mask: 1.0 for the steps inside the episode, ``(B, L)``
        :param deterministic: return the mean action
        :return: ``(B, action_dim)``
        """
        return self._predict(self.history_features(observations, history_actions, history_mask), deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Scaled actions from window features ``(B, history_dim)``."""
        assert isinstance(observation, th.Tensor)
        return self.actor(self.actor_input(observation), deterministic)

    def reset_noise(self, batch_size: int = 1) -> None:
        self.actor.reset_noise(batch_size=batch_size)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        self.critic.train(mode)
        self.history_encoder.train(mode)
        self.observation_encoder.train(mode)
        self.features_extractor.train(mode)
        self.training = mode

    def window_tensors(self, window: HistoryWindow | HistoryState) -> th.Tensor:
        """Window features of a :class:`HistoryWindow` (or state) on the policy's device."""
        obs: PyTorchObs
        if isinstance(window.observations, dict):
            obs = {key: th.as_tensor(value, device=self.device) for key, value in window.observations.items()}
        else:
            obs = th.as_tensor(window.observations, device=self.device)
        actions = th.as_tensor(window.history_actions, device=self.device, dtype=th.float32)
        mask = th.as_tensor(window.history_mask, device=self.device, dtype=th.float32)
        return self.history_features(obs, actions, mask)

    def scaled_actions(self, window: HistoryWindow, deterministic: bool = False) -> np.ndarray:
        """Actions in [-1, 1] (as stored in the buffer) for every env of ``window``."""
        with th.no_grad():
            return self._predict(self.window_tensors(window), deterministic).cpu().numpy().reshape(
                (-1, *self.action_space.shape)  # type: ignore[misc,arg-type]
            )

    def _prepare_observation(self, observation: np.ndarray | dict[str, np.ndarray]) -> tuple[Any, bool, int]:
        """Check the shape, transpose images like SB3 does, and return ``(batched obs, vectorized, n_envs)``."""
        if isinstance(observation, dict):
            assert isinstance(self.observation_space, spaces.Dict)
            obs: Any = {
                key: maybe_transpose(np.asarray(value), self.observation_space[key]) for key, value in observation.items()
            }
            missing = set(self.observation_space.spaces) - set(obs)
            if missing:
                raise ValueError(f"The observation dict lacks the keys {sorted(missing)} of the observation space")
        else:
            if isinstance(self.observation_space, spaces.Dict):
                raise ValueError(f"This model expects a dict observation with keys {list(self.observation_space.spaces)}")
            obs = maybe_transpose(np.asarray(observation), self.observation_space)
        vectorized = is_vectorized_observation(obs, self.observation_space)  # raises a clear ValueError on bad shapes
        if isinstance(obs, dict):
            space: Any = self.observation_space
            obs = {key: value.reshape((-1, *space[key].shape)) for key, value in obs.items()}
            n_envs = next(iter(obs.values())).shape[0]
        else:
            obs = obs.reshape((-1, *self.observation_space.shape))  # type: ignore[misc,arg-type]
            n_envs = obs.shape[0]
        return obs, vectorized, n_envs

    def _check_state(self, state: Any, n_envs: int) -> HistoryState:
        if not isinstance(state, tuple) or len(state) != 4:
            raise ValueError(
                "state must be the HistoryState returned by a previous predict() call of an EPR model (or None to "
                f"start a fresh window), got {type(state).__name__}"
            )
        state = HistoryState(*state)
        mask = np.asarray(state.history_mask)
        if mask.ndim != 2 or mask.shape[1] != self.history_length:
            length = mask.shape[1] if mask.ndim == 2 else "unknown"
            raise ValueError(
                f"The state passed to predict() holds windows of length {length}, but this model has "
                f"history_length={self.history_length}. Pass state=None to start a fresh window."
            )
        if mask.shape[0] != n_envs:
            raise ValueError(f"The state passed to predict() is for {mask.shape[0]} envs, but the observation has {n_envs}")
        return state

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, HistoryState]:
        """
        Act from the history window, in the style of sb3-contrib's RecurrentPPO.

        :param observation: the current observation o_t (single or vectorized)
        :param state: the window returned by the previous call; None starts a fresh window from ``observation``
        :param episode_start: where True, the window restarts from ``observation`` (as given by evaluate_policy)
        :param deterministic: return the mean action of the tanh-Gaussian
        :return: the action (in the env's bounds) and the new state (the window with the action just chosen)
        """
        self.set_training_mode(False)
        obs, vectorized, n_envs = self._prepare_observation(observation)
        window = HistoryWindow(self.observation_space, self.action_space, self.history_length, n_envs)  # type: ignore[arg-type]
        if state is None:
            window.reset(obs)
        else:
            checked = self._check_state(state, n_envs)
            window.load_state(checked)
            starts = None if episode_start is None else np.asarray(episode_start, dtype=bool).reshape(n_envs)
            window.push(checked.last_actions, obs, starts)
        scaled = self.scaled_actions(window, deterministic)
        actions = self.unscale_action(scaled)
        new_state = window.to_state(scaled)
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, new_state


MlpPolicy = EPRPolicy


class CnnPolicy(EPRPolicy):
    """EPRPolicy with SB3's NatureCNN applied to each image of the window (shared weights)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)  # type: ignore[misc]


class MultiInputPolicy(EPRPolicy):
    """EPRPolicy with SB3's CombinedExtractor (a CNN per image key, flatten otherwise) for Dict observations."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)  # type: ignore[misc]
