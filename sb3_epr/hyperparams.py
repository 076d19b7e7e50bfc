"""
Optuna search space for EPR, in rl-zoo3's sampler / converter format.

:func:`sample_epr_params` goes into ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["epr"]`` and
:func:`convert_epr_params` into ``HYPERPARAMS_CONVERTER["epr"]`` (used by ``--trial-id`` to rebuild the
hyper-parameters of a stored trial); :mod:`sb3_epr.zoo` registers both. The search space is sized for a CPU.
Keys that are not sampled (``history_length``, ``n_timesteps``, ``learning_starts``, ...) keep their value from the
YAML config, so a POMDP entry keeps its window length.
"""

from typing import Any

import optuna

# Named widths of the actor (pi), the encoders (f, g) and the critic's hidden layer (qf)
NET_ARCHS: dict[str, dict[str, list[int]]] = {
    "small": dict(pi=[64, 64], f=[64, 64], g=[64, 64], qf=[64]),
    "medium": dict(pi=[256, 256], f=[256, 256], g=[256, 256], qf=[128]),
    "big": dict(pi=[256, 256], f=[512, 512], g=[512, 512], qf=[256]),
}


def convert_epr_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn the raw values of an Optuna trial into EPR keyword arguments.

    :param sampled_params: ``trial.params`` of a trial sampled by :func:`sample_epr_params`
    :return: keyword arguments for :class:`sb3_epr.EPR` (``gamma``, ``batch_size``, ``policy_kwargs``, ...)
    """
    hyperparams = dict(sampled_params)
    hyperparams["gamma"] = 1 - hyperparams.pop("one_minus_gamma")
    hyperparams["batch_size"] = 2 ** hyperparams.pop("batch_size_pow")
    net_arch = hyperparams.pop("net_arch")
    if net_arch not in NET_ARCHS:
        raise ValueError(f"net_arch must be one of {sorted(NET_ARCHS)}, got {net_arch!r}")
    hyperparams["policy_kwargs"] = dict(net_arch={key: list(widths) for key, widths in NET_ARCHS[net_arch].items()})
    if "train_freq" in hyperparams:
        # update-to-data ratio of 1 (for n_envs=1), as rl-zoo3 does for SAC
        hyperparams["gradient_steps"] = hyperparams["train_freq"]
    return hyperparams


def sample_epr_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for EPR hyper-parameters (rl-zoo3's sampler signature).

    :param trial: the Optuna trial
    :param n_actions: dimension of the action space (unused, part of rl-zoo3's signature)
    :param n_envs: number of envs (unused)
    :param additional_args: rl-zoo3's extra arguments (HER settings; unused, EPR has no HER)
    :return: keyword arguments for :class:`sb3_epr.EPR`
    """
    one_minus_gamma = trial.suggest_float("one_minus_gamma", 0.0001, 0.03, log=True)
    params = {
        "one_minus_gamma": one_minus_gamma,
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 2e-3, log=True),
        "model_learning_rate": trial.suggest_float("model_learning_rate", 1e-5, 2e-3, log=True),
        # 32 to 512
        "batch_size_pow": trial.suggest_int("batch_size_pow", 5, 9),
        "train_freq": trial.suggest_int("train_freq", 1, 8),
        "tau": trial.suggest_float("tau", 0.001, 0.08, log=True),
        "model_tau": trial.suggest_float("model_tau", 0.001, 0.08, log=True),
        "embedding_dim": trial.suggest_categorical("embedding_dim", [32, 64, 128]),
        "n_random_features": trial.suggest_categorical("n_random_features", [128, 256, 512]),
        "normalization_coef": trial.suggest_float("normalization_coef", 0.1, 10.0, log=True),
        "critic_trains_encoder": trial.suggest_categorical("critic_trains_encoder", [True, False]),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }
    trial.set_user_attr("gamma", 1 - one_minus_gamma)
    trial.set_user_attr("batch_size", 2 ** int(params["batch_size_pow"]))  # type: ignore[call-overload]
    return convert_epr_params(params)
