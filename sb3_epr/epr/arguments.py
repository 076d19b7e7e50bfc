"""
The checks of EPR's constructor arguments: each refuses, naming the argument and the expected range, a value that
would fail later or train into NaN, before anything is built.
"""

from typing import Any

import numpy as np


# EPR's arguments that it hands to the policy itself, so the user's policy_kwargs may not name them
ALGORITHM_POLICY_ARGUMENTS = (
    "history_length", "embedding_dim", "n_random_features", "energy_lambda", "critic_trains_encoder",
    "model_learning_rate",
)  # fmt: skip


def check_policy_kwargs(policy_kwargs: dict[str, Any] | None) -> None:
    """Refuse ``policy_kwargs`` that name one of EPR's own arguments (EPR would override it without a word)."""
    given_twice = sorted(set(policy_kwargs or {}) & set(ALGORITHM_POLICY_ARGUMENTS))
    if given_twice:
        raise ValueError(
            f"policy_kwargs {given_twice} are arguments of EPR itself, which passes them to the policy: give them "
            "to EPR(...) (in an rl-zoo3 config, as hyper-parameters), not in policy_kwargs"
        )


def check_arguments(**values: Any) -> None:  # noqa: C901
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
    check_ent_coef(values["ent_coef"], values["target_entropy"])
    check_diagnostics_interval(values["diagnostics_interval"])
    check_gradient_scale(values["critic_encoder_grad_scale"])
    check_target_min_heads(values["target_min_heads"])

def check_ent_coef(ent_coef: Any, target_entropy: Any) -> None:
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


def check_diagnostics_interval(value: Any) -> None:
    """``diagnostics_interval``: an integer >= 0 (0: no diagnostics)."""
    is_int = isinstance(value, int | np.integer) and not isinstance(value, bool)
    if not is_int or value < 0:
        raise ValueError(f"diagnostics_interval must be an integer >= 0 (0: no diagnostics), got {value!r}")


def check_gradient_scale(value: Any) -> None:
    """``critic_encoder_grad_scale``: a number in (0, 1]."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 < float(value) <= 1.0:
        raise ValueError(f"critic_encoder_grad_scale must be a number in (0, 1], got {value!r}")


def check_target_min_heads(value: Any, n_critics: int | None = None) -> None:
    """``target_min_heads``: None, or an integer M >= 1 (at most the policy's ``n_critics`` once it is known)."""
    if value is None:
        return
    is_int = isinstance(value, int | np.integer) and not isinstance(value, bool)
    if not is_int or value < 1:
        raise ValueError(
            f"target_min_heads must be None (the minimum over every critic head) or an integer >= 1, got {value!r}"
        )
    if n_critics is not None and value > n_critics:
        raise ValueError(
            f"target_min_heads={value} is more than the policy's {n_critics} critic heads: give at most "
            f"n_critics={n_critics}, or more heads with policy_kwargs=dict(n_critics=...)"
        )
