"""
Sequence encoders: a window of L steps to one feature vector, the building blocks of history encoders.

A window x_t of L steps is given as ``steps`` ``(B, L, D)``, step k holding the features of the observation
o_{t-L+1+k} and the action a_{t-L+k} that led to it (zero where it is not known), and a ``mask`` ``(B, L)`` that
is 1 for the steps inside the episode and 0 for the padding before the episode's first step. Three sequence
encoders:

- ``"mlp"`` (:class:`FlattenSequenceEncoder`): the concatenated window (the padding zeroed) and its mask, for an MLP
  to read; this is what EPR's f and the paper's "MLP history" baseline read
- ``"gru"`` (:class:`GRUSequenceEncoder`): a GRU over the L steps, its last hidden state; the hidden state is reset to
  zero at every padded step, so the padding cannot change the output
- ``"transformer"`` (:class:`TransformerSequenceEncoder`): a small causal Transformer (learned positional embedding,
  pre-norm blocks) read out at the last position; the padded steps are masked out of the attention keys

They are used in two places:

- :class:`HistoryWrapperExtractor`, an SB3 features extractor for SAC (or any SB3 algorithm) on the observations of
  rl-zoo3's ``HistoryWrapper(horizon=L)`` (the paper's model-free baselines SAC+MLP, SAC+GRU, SAC+Transformer)::

      SAC("MlpPolicy", HistoryWrapper(gym.make("HalfCheetahNoVel-v5"), horizon=4),
          policy_kwargs=dict(features_extractor_class=HistoryWrapperExtractor,
                             features_extractor_kwargs=dict(history_length=4, encoder="gru")))

- :class:`WindowEmbedding`, EPR's history encoder f(x_t, a_t) built on a sequence encoder
  (``EPR(..., policy_kwargs=dict(history_encoder="gru"))``).
"""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

SEQUENCE_ENCODER_NAMES: tuple[str, ...] = ("mlp", "gru", "transformer")


class SequenceEncoder(nn.Module):
    """
    Base class: maps a window of L steps and its mask to ``(B, features_dim)``.

    :param step_dim: D, the size of one step (observation features and previous action)
    :param history_length: L, the number of steps in the window
    """

    features_dim: int

    def __init__(self, step_dim: int, history_length: int) -> None:
        super().__init__()
        if int(step_dim) < 1 or int(history_length) < 1:
            raise ValueError(f"step_dim and history_length must be positive, got {step_dim} and {history_length}")
        self.step_dim = int(step_dim)
        self.history_length = int(history_length)

    def check_shapes(self, steps: th.Tensor, mask: th.Tensor) -> None:
        """Raise a clear ValueError when ``steps`` is not ``(B, L, D)`` or ``mask`` is not ``(B, L)``."""
        expected = (self.history_length, self.step_dim)
        if steps.dim() != 3 or tuple(steps.shape[1:]) != expected or tuple(mask.shape) != tuple(steps.shape[:2]):
            raise ValueError(
                f"{type(self).__name__} expects steps (B, {expected[0]}, {expected[1]}) and mask (B, {expected[0]}), "
                f"got {tuple(steps.shape)} and {tuple(mask.shape)}"
            )

    def forward(self, steps: th.Tensor, mask: th.Tensor) -> th.Tensor:
        """
        :param steps: the window's steps, ``(B, L, D)``
        :param mask: 1.0 for the steps inside the episode, 0.0 for the padding before it, ``(B, L)``
        :return: the window's features, ``(B, features_dim)``
        """
        raise NotImplementedError


def _zero_padding(steps: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """The steps with the padded ones (mask 0) set to zero, also where they held NaN or inf."""
    return th.where(mask.unsqueeze(-1) > 0.5, steps, 0.0)


class FlattenSequenceEncoder(SequenceEncoder):
    """
    ``"mlp"``: the concatenated window x_t, padded steps zeroed, followed by the mask (for L > 1), as EPR's f reads it.
    It has no weights: the MLP that reads it comes after.

    :param step_dim: D, the size of one step
    :param history_length: L
    """

    def __init__(self, step_dim: int, history_length: int) -> None:
        super().__init__(step_dim, history_length)
        self.features_dim = self.history_length * self.step_dim + (self.history_length if self.history_length > 1 else 0)

    def forward(self, steps: th.Tensor, mask: th.Tensor) -> th.Tensor:
        self.check_shapes(steps, mask)
        flat = _zero_padding(steps, mask).flatten(1)
        return th.cat([flat, mask], dim=1) if self.history_length > 1 else flat


class GRUSequenceEncoder(SequenceEncoder):
    """
    ``"gru"``: a GRU over the L steps of x_t; the feature is its hidden state after the last step o_t.

    The hidden state is set to zero at every padded step (and the padded inputs are zeroed), so the GRU runs over
    the valid suffix of the window from a zero state: the content of the padding cannot change the output.

    :param step_dim: D, the size of one step
    :param history_length: L
    :param hidden_dim: the GRU's hidden size (the features' size)
    """

    def __init__(self, step_dim: int, history_length: int, hidden_dim: int = 64) -> None:
        super().__init__(step_dim, history_length)
        if int(hidden_dim) < 1:
            raise ValueError(f"hidden_dim must be positive, got {hidden_dim}")
        self.hidden_dim = int(hidden_dim)
        self.features_dim = self.hidden_dim
        self.cell = nn.GRUCell(self.step_dim, self.hidden_dim)

    def forward(self, steps: th.Tensor, mask: th.Tensor) -> th.Tensor:
        self.check_shapes(steps, mask)
        valid = (mask > 0.5).unsqueeze(-1)
        inputs = _zero_padding(steps, mask)
        hidden = steps.new_zeros(steps.shape[0], self.hidden_dim)
        for k in range(self.history_length):
            # padded step: the state is reset to 0, whatever its input held
            hidden = th.where(valid[:, k], self.cell(inputs[:, k], hidden), 0.0)
        return hidden


class _PreNormBlock(nn.Module):
    """x + MultiHeadAttention(LayerNorm(x)), then x + MLP(LayerNorm(x)), with a boolean attention mask."""

    def __init__(self, model_dim: int, n_heads: int, ff_dim: int) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.norm_attention = nn.LayerNorm(model_dim)
        self.qkv = nn.Linear(model_dim, 3 * model_dim)
        self.out = nn.Linear(model_dim, model_dim)
        self.norm_ff = nn.LayerNorm(model_dim)
        self.ff = nn.Sequential(nn.Linear(model_dim, ff_dim), nn.GELU(), nn.Linear(ff_dim, model_dim))

    def forward(self, x: th.Tensor, allowed: th.Tensor) -> th.Tensor:
        """
        :param x: ``(B, L, model_dim)``
        :param allowed: ``(B, 1, L, L)`` boolean, True where query i may attend to key j
        """
        batch, length, model_dim = x.shape
        qkv = self.qkv(self.norm_attention(x)).view(batch, length, 3, self.n_heads, model_dim // self.n_heads)
        query, key, value = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, L, head_dim)
        attended = F.scaled_dot_product_attention(query, key, value, attn_mask=allowed)
        x = x + self.out(attended.transpose(1, 2).reshape(batch, length, model_dim))
        return x + self.ff(self.norm_ff(x))


class TransformerSequenceEncoder(SequenceEncoder):
    """
    ``"transformer"``: a small causal Transformer over the L steps of x_t (as the Trajectory Transformer), read out
    at the last position (o_t), after a final LayerNorm.

    Each step is projected to ``model_dim`` and a learned positional embedding is added; the ``n_layers`` pre-norm
    blocks use causal attention in which the padded steps are masked out as keys (a padded step attends only to
    itself, so that every attention row stays finite; no valid step reads it).

    :param step_dim: D, the size of one step
    :param history_length: L (the number of learned positions)
    :param model_dim: width of the blocks (the features' size)
    :param n_heads: attention heads (must divide ``model_dim``)
    :param n_layers: number of pre-norm blocks
    :param ff_dim: hidden width of each block's MLP (default ``2 * model_dim``)
    """

    def __init__(
        self,
        step_dim: int,
        history_length: int,
        model_dim: int = 64,
        n_heads: int = 2,
        n_layers: int = 1,
        ff_dim: int | None = None,
    ) -> None:
        super().__init__(step_dim, history_length)
        ff_dim = 2 * int(model_dim) if ff_dim is None else int(ff_dim)
        if min(int(model_dim), int(n_heads), int(n_layers), ff_dim) < 1 or int(model_dim) % int(n_heads) != 0:
            raise ValueError(
                "model_dim, n_heads, n_layers and ff_dim must be positive and n_heads must divide model_dim, got "
                f"model_dim={model_dim}, n_heads={n_heads}, n_layers={n_layers}, ff_dim={ff_dim}"
            )
        self.model_dim = int(model_dim)
        self.features_dim = self.model_dim
        self.input_projection = nn.Linear(self.step_dim, self.model_dim)
        self.position_embedding = nn.Parameter(th.empty(self.history_length, self.model_dim))
        nn.init.normal_(self.position_embedding, std=0.02)
        self.blocks = nn.ModuleList(_PreNormBlock(self.model_dim, int(n_heads), ff_dim) for _ in range(int(n_layers)))
        self.final_norm = nn.LayerNorm(self.model_dim)
        self.causal_mask: th.Tensor
        causal = th.ones(self.history_length, self.history_length, dtype=th.bool).tril()
        self.register_buffer("causal_mask", causal, persistent=False)

    def forward(self, steps: th.Tensor, mask: th.Tensor) -> th.Tensor:
        self.check_shapes(steps, mask)
        valid = mask > 0.5
        x = self.input_projection(_zero_padding(steps, mask)) + self.position_embedding
        diagonal = th.eye(self.history_length, dtype=th.bool, device=steps.device)
        allowed = (self.causal_mask & (valid.unsqueeze(1) | diagonal)).unsqueeze(1)  # (B, 1, L query, L key)
        for block in self.blocks:
            x = block(x, allowed)
        return self.final_norm(x[:, -1])


def make_sequence_encoder(name: str, step_dim: int, history_length: int, **kwargs: Any) -> SequenceEncoder:
    """
    Build a sequence encoder by name.

    :param name: one of :data:`SEQUENCE_ENCODER_NAMES` (``"mlp"``, ``"gru"``, ``"transformer"``)
    :param step_dim: D, the size of one step
    :param history_length: L
    :param kwargs: the encoder's widths (``hidden_dim`` for the GRU; ``model_dim``, ``n_heads``, ``n_layers``,
        ``ff_dim`` for the Transformer)
    """
    classes: dict[str, type[SequenceEncoder]] = {
        "mlp": FlattenSequenceEncoder,
        "gru": GRUSequenceEncoder,
        "transformer": TransformerSequenceEncoder,
    }
    if name not in classes:
        raise ValueError(f"Unknown sequence encoder {name!r}: expected one of {list(SEQUENCE_ENCODER_NAMES)}")
    try:
        return classes[name](step_dim, history_length, **kwargs)
    except TypeError as error:
        raise ValueError(f"Bad arguments {kwargs} for the {name!r} sequence encoder: {error}") from error


# ---------------------------------------------------------------------------------------------- rl-zoo3 HistoryWrapper
def _is_tiled(values: np.ndarray, period: int) -> bool:
    return bool(np.array_equal(values, np.tile(values[:period], len(values) // period)))


def history_wrapper_layout(
    observation_space: spaces.Space, history_length: int, action_dim: int | None = None
) -> tuple[int, int]:
    """
    The sizes ``(obs_dim, action_dim)`` of one step of rl-zoo3's ``HistoryWrapper(horizon=L)`` observation, which is
    ``[o_{t-L+1}, ..., o_t, a_{t-L}, ..., a_{t-1}]`` flattened, with the bounds ``tile(obs bounds, L)`` then
    ``tile(action bounds, L)``.

    ``action_dim`` is checked against the space's bounds (both blocks must repeat with the step's period); if it is
    None, it is inferred from the bounds, when exactly one split fits them (always true of the MuJoCo and Pendulum
    ``NoVel`` ids, whose observation and action bounds differ), else a ValueError asks for it.

    :param observation_space: the wrapper's flat Box observation space
    :param history_length: L, the wrapper's ``horizon``
    :param action_dim: the env's action size, or None to infer it
    """
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise ValueError(f"HistoryWrapper observations are a flat Box, got {observation_space}")
    length = int(history_length)
    size = observation_space.shape[0]
    if length < 1 or size % length != 0 or size // length < 2:
        raise ValueError(
            f"An observation of size {size} is not rl-zoo3's HistoryWrapper(horizon={history_length}) layout "
            "(L observations then L actions): check history_length"
        )
    step = size // length

    def fits(candidate: int) -> bool:
        split = length * (step - candidate)
        return all(
            _is_tiled(bound[:split], step - candidate) and _is_tiled(bound[split:], candidate)
            for bound in (observation_space.low, observation_space.high)
        )

    if action_dim is not None:
        if not 0 < int(action_dim) < step or not fits(int(action_dim)):
            raise ValueError(
                f"action_dim={action_dim} does not fit the bounds of {observation_space} as rl-zoo3's "
                f"HistoryWrapper(horizon={length}) layout (tile(obs bounds, L), then tile(action bounds, L))"
            )
        return step - int(action_dim), int(action_dim)
    candidates = [a for a in range(1, step) if fits(a)]
    if len(candidates) != 1:
        raise ValueError(
            f"Cannot infer the action size from the bounds of {observation_space} (candidates {candidates}): pass "
            "action_dim in features_extractor_kwargs"
        )
    return step - candidates[0], candidates[0]


class HistoryWrapperExtractor(BaseFeaturesExtractor):
    """
    SB3 features extractor for rl-zoo3's ``HistoryWrapper(horizon=L)`` observations: it undoes the wrapper's layout
    ``[o_{t-L+1}, ..., o_t, a_{t-L}, ..., a_{t-1}]`` into L steps ``(o_{t-L+1+k}, a_{t-L+k})`` (each observation with
    the action that led to it) and applies a sequence encoder.

    HistoryWrapper zero-pads at reset (observations and actions); the window's mask is derived from that: the
    steps before the first step that holds a non-zero value are padding, and the last step (o_t) is always inside the
    episode. This is exact for raw observations unless an observation and the action before it are both exactly
    zero at the episode's first steps (a measure-zero event for the MuJoCo and Pendulum ids); it is not with
    observation normalisation before the encoder (``normalize: True`` in rl-zoo3 moves the zero padding), so
    pass ``mask_padding=False`` there: the padding is then read as data (as the plain MLP baseline reads it).

    Usage in an rl-zoo3 YAML (rl-zoo3 ``eval``s ``policy_kwargs`` in its ``exp_manager`` module, where ``importlib``
    is in scope)::

        policy_kwargs: "dict(features_extractor_class=importlib.import_module(
          'sb3_epr.common.history_encoders').HistoryWrapperExtractor,
          features_extractor_kwargs=dict(history_length=4, encoder='gru'))"

    :param observation_space: the wrapper's flat Box space
    :param history_length: L, the wrapper's ``horizon``
    :param encoder: ``"mlp"``, ``"gru"`` or ``"transformer"``
    :param action_dim: the env's action size (default: inferred from the space's bounds)
    :param mask_padding: derive the mask of the zero padding (else every step counts as inside the episode)
    :param encoder_kwargs: widths of the encoder (see :func:`make_sequence_encoder`)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        history_length: int = 4,
        encoder: str = "gru",
        action_dim: int | None = None,
        mask_padding: bool = True,
        encoder_kwargs: dict[str, Any] | None = None,
    ) -> None:
        obs_dim, act_dim = history_wrapper_layout(observation_space, history_length, action_dim)
        sequence_encoder = make_sequence_encoder(encoder, obs_dim + act_dim, int(history_length), **(encoder_kwargs or {}))
        super().__init__(observation_space, sequence_encoder.features_dim)
        self.history_length = int(history_length)
        self.obs_dim = obs_dim
        self.action_dim = act_dim
        self.mask_padding = mask_padding
        self.encoder = sequence_encoder

    def window(self, observations: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        The steps and the mask of flat HistoryWrapper observations.

        :param observations: ``(B, L * (obs_dim + action_dim))``
        :return: steps ``(B, L, obs_dim + action_dim)`` and mask ``(B, L)``
        """
        batch, length = observations.shape[0], self.history_length
        split = length * self.obs_dim
        obs = observations[:, :split].reshape(batch, length, self.obs_dim)
        actions = observations[:, split:].reshape(batch, length, self.action_dim)
        steps = th.cat([obs, actions], dim=2)
        if not self.mask_padding:
            return steps, steps.new_ones(batch, length)
        nonzero = (steps != 0).any(dim=2)
        nonzero[:, -1] = True
        # inside the episode: at or after the first step holding a non-zero value
        return steps, (th.cumsum(nonzero.to(th.int32), dim=1) > 0).to(steps.dtype)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        steps, mask = self.window(observations)
        return self.encoder(steps, mask)


# ---------------------------------------------------------------------------------------------- EPR's f
def flat_window_size(history_length: int, step_dim: int, action_dim: int) -> int:
    """
    The size of the flat window x_t (``EPRPolicy.history_features``): L step features, the L - 1 actions between
    them, and the mask of the L steps for L > 1.

    :param history_length: L
    :param step_dim: F, the per-step observation features
    :param action_dim: A
    """
    return history_length * step_dim + (history_length - 1) * action_dim + (history_length if history_length > 1 else 0)


def history_steps(history: th.Tensor, history_length: int, step_dim: int, action_dim: int) -> tuple[th.Tensor, th.Tensor]:
    """
    Split the flat window x_t (the layout of ``EPRPolicy.history_features``, without a_t) into steps.

    The flat layout is ``[step features (L * F), actions a_{t-L+1}, ..., a_{t-1} ((L - 1) * A), mask (L, for L > 1)]``.
    Step k pairs the features of o_{t-L+1+k} with the action a_{t-L+k} before it; a_{t-L} is outside the window, so
    the first step's action is zero (as for the episode's first step).

    :param history: ``(B, L * F + (L - 1) * A + (L if L > 1 else 0))``
    :param history_length: L
    :param step_dim: F, the per-step observation features
    :param action_dim: A
    :return: steps ``(B, L, F + A)`` and mask ``(B, L)``
    """
    batch, length = history.shape[0], history_length
    features_end = length * step_dim
    actions_end = features_end + (length - 1) * action_dim
    mask_end = flat_window_size(length, step_dim, action_dim)
    if history.dim() != 2 or history.shape[1] != mask_end:
        raise ValueError(f"Expected a flat window of shape (batch, {mask_end}), got {tuple(history.shape)}")
    features = history[:, :features_end].reshape(batch, length, step_dim)
    between = history[:, features_end:actions_end].reshape(batch, length - 1, action_dim)
    previous_actions = th.cat([history.new_zeros(batch, 1, action_dim), between], dim=1)
    mask = history[:, actions_end:mask_end] if length > 1 else history.new_ones(batch, 1)
    return th.cat([features, previous_actions], dim=2), mask


def window_steps(
    window: th.Tensor, history_length: int, step_dim: int, action_dim: int
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    Split the flat input of EPR's f, ``[x_t, a_t]``, into the steps of x_t (see :func:`history_steps`) and a_t.

    :param window: ``(B, L * F + (L - 1) * A + (L if L > 1 else 0) + A)``
    :param history_length: L
    :param step_dim: F, the per-step observation features
    :param action_dim: A
    :return: steps ``(B, L, F + A)``, mask ``(B, L)`` and a_t ``(B, A)``
    """
    history_dim = flat_window_size(history_length, step_dim, action_dim)
    if window.dim() != 2 or window.shape[1] != history_dim + action_dim:
        raise ValueError(f"Expected a flat window of size {history_dim + action_dim}, got {tuple(window.shape)}")
    steps, mask = history_steps(window[:, :history_dim], history_length, step_dim, action_dim)
    return steps, mask, window[:, history_dim:]


class WindowEmbedding(nn.Module):
    """
    EPR's history encoder f(x_t, a_t) with a sequence encoder: ``head([encoder(steps of x_t), a_t])``.

    It reads the same flat input as the MLP f (``[history_features(x_t), a_t]``, see :func:`window_steps`), so it
    replaces it as is, and a longer window L costs no wider input layer.

    :param encoder: the sequence encoder, for steps of size ``step_dim + action_dim``
    :param head: the MLP from ``encoder.features_dim + action_dim`` to the embedding size d
    :param history_length: L
    :param step_dim: F, the per-step observation features
    :param action_dim: A
    """

    def __init__(self, encoder: SequenceEncoder, head: nn.Module, history_length: int, step_dim: int, action_dim: int):
        super().__init__()
        if encoder.step_dim != step_dim + action_dim or encoder.history_length != history_length:
            raise ValueError(
                f"The encoder reads steps of size {encoder.step_dim} over {encoder.history_length} steps, expected "
                f"{step_dim + action_dim} over {history_length}"
            )
        self.encoder = encoder
        self.head = head
        self.history_length = history_length
        self.step_dim = step_dim
        self.action_dim = action_dim

    def forward(self, window: th.Tensor) -> th.Tensor:
        """
        :param window: ``[history_features(x_t), a_t]``, see :func:`window_steps`
        :return: f(x_t, a_t), ``(B, d)`` (not normalised)
        """
        steps, mask, actions = window_steps(window, self.history_length, self.step_dim, self.action_dim)
        return self.head(th.cat([self.encoder(steps, mask), actions], dim=1))

    @property
    def encoding_dim(self) -> int:
        """The size of :meth:`encode_history`'s output: the sequence encoder's ``features_dim``."""
        return self.encoder.features_dim

    def encode_history(self, history: th.Tensor) -> th.Tensor:
        """
        The sequence encoder's output on the window x_t alone, before a_t and the head join it: an action-free
        encoding of the window (what the actor may read, ``EPRPolicy(actor_reads_encoding=True)``).

        :param history: ``history_features(x_t)``, without a_t
        :return: ``(B, encoding_dim)``
        """
        steps, mask = history_steps(history, self.history_length, self.step_dim, self.action_dim)
        return self.encoder(steps, mask)
