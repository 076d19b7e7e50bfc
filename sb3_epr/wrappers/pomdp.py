"""
Masked-velocity POMDPs for the Gymnasium MuJoCo ``v5`` locomotion/control tasks.

Same convention as RL Zoo's ``NoVel`` environments (:class:`rl_zoo3.wrappers.MaskVelocityWrapper`):
the observation is multiplied by a 0/1 mask, so the shape of the observation space is unchanged and the
velocity entries are always zero.

The indices are not hard-coded: they are derived from the environment's model (``nq``, ``nv``, number of
bodies) and its observation flags (``exclude_current_positions_from_observation``, ``include_*_in_observation``),
following the ``_get_obs()`` implementation of each ``v5`` env. The resulting layout is checked against the
observation space size and against ``env.unwrapped.observation_structure`` when the env provides it.

Layouts (names of the segments, in observation order):

- HalfCheetah, Hopper, Walker2d, Swimmer, InvertedPendulum: ``qpos`` (``qpos[skipped:]``), ``qvel``
- Ant: ``qpos``, ``qvel``, ``cfrc_ext``
- Humanoid: ``qpos``, ``qvel``, ``cinert``, ``cvel``, ``qfrc_actuator``, ``cfrc_ext``
- InvertedDoublePendulum: ``cart_pos`` (``qpos[:1]``), ``sin_qpos``, ``cos_qpos``, ``qvel``, ``qfrc_constraint``
- Reacher: ``cos_qpos``, ``sin_qpos``, ``target_pos`` (``qpos[2:]``), ``qvel`` (``qvel[:2]``),
  ``fingertip_to_target``

Masked by default (:data:`DEFAULT_MASKED_TERMS`): ``qvel`` and ``cvel``.

- ``cvel`` (Humanoid, com-based 6D body velocities) is a linear function of ``qvel``: leaving it visible would
  leak the velocities, so it is masked (the honest POMDP choice).
- ``qfrc_actuator`` (Humanoid) is kept: the Humanoid actuators are plain motors (force = gear * ctrl),
  so it only depends on the action and the posture, not on the velocity (checked in the tests).
- ``cfrc_ext`` (Ant, Humanoid contact forces) is kept: it is what a force/touch sensor measures. Note that
  it is only computed by ``mj_step``/``mj_rnePostConstraint`` (not by ``mj_forward``), and that contact forces
  depend on the velocity through the contact solver (impact damping), so it carries *some* velocity
  information. Pass ``mask_terms=("qvel", "cvel", "cfrc_ext")`` for a stricter POMDP.
- ``qfrc_constraint`` (InvertedDoublePendulum, slider-limit force, zero except at the limit) is kept.

The masked-velocity envs are registered as ``<Name>NoVel-v5`` (e.g. ``HalfCheetahNoVel-v5``), see
:func:`register_no_vel_envs`. The classic-control ``NoVel`` envs (``PendulumNoVel-v1``, ``CartPoleNoVel-v1``, ...)
are registered here too (:func:`register_classic_no_vel_envs`), with the same ids and the same masks as
``rl_zoo3.import_envs`` (:data:`CLASSIC_VELOCITY_INDICES` is rl-zoo3's ``MaskVelocityWrapper.velocity_indices``),
but without importing rl-zoo3, which stays an optional extra. Importing ``rl_zoo3.import_envs`` afterwards
re-registers the same ids with rl-zoo3's own, equivalent, entry points.
"""

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import register

# Segments of the observation that are masked by default
DEFAULT_MASKED_TERMS: tuple[str, ...] = ("qvel", "cvel")

# All segment names used in the layouts
ALL_TERMS: tuple[str, ...] = (
    "qpos",
    "qvel",
    "cinert",
    "cvel",
    "qfrc_actuator",
    "cfrc_ext",
    "cart_pos",
    "sin_qpos",
    "cos_qpos",
    "qfrc_constraint",
    "target_pos",
    "fingertip_to_target",
)

# Gymnasium MuJoCo v5 envs for which a masked-velocity variant is registered
NO_VEL_MUJOCO_ENVS: tuple[str, ...] = (
    "HalfCheetah-v5",
    "Hopper-v5",
    "Walker2d-v5",
    "Ant-v5",
    "Humanoid-v5",
    "Swimmer-v5",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Reacher-v5",
)


# Classic-control envs and their velocity entries, as in rl-zoo3's ``MaskVelocityWrapper.velocity_indices``
CLASSIC_VELOCITY_INDICES: dict[str, tuple[int, ...]] = {
    "CartPole-v1": (1, 3),
    "MountainCar-v0": (1,),
    "MountainCarContinuous-v0": (1,),
    "Pendulum-v1": (2,),
    "LunarLander-v3": (2, 3, 5),
    "LunarLanderContinuous-v3": (2, 3, 5),
}


def _no_vel_id(env_id: str) -> str:
    name, version = env_id.split("-v")
    return f"{name}NoVel-v{version}"


def _structure(env: Any) -> dict[str, int]:
    """The public ``observation_structure`` of a Gymnasium MuJoCo ``v5`` env (sizes of its observation's parts)."""
    structure = getattr(env, "observation_structure", None)
    if not isinstance(structure, dict):
        raise NotImplementedError(f"{type(env).__name__} has no observation_structure: not a Gymnasium MuJoCo v5 env")
    return structure


def _skipped_qpos(env: Any) -> int:
    """How many positions the observation leaves out (``exclude_current_positions_from_observation``)."""
    return int(_structure(env).get("skipped_qpos", 0))


def _included(env: Any, part: str) -> bool:
    """Whether the observation holds ``part`` (``include_<part>_in_observation``)."""
    return int(_structure(env).get(part, 0)) > 0


def observation_layout(env: gym.Env) -> list[tuple[str, int]]:
    """
    Describe the flat observation of a Gymnasium MuJoCo ``v5`` env as ordered ``(segment_name, size)`` pairs.

    The sizes are computed from the env's model (``nq``, ``nv``, ``nbody``) and observation flags.

    :param env: A (possibly wrapped) Gymnasium MuJoCo ``v5`` environment
    :return: The ordered list of ``(name, size)`` segments, their sizes sum to the observation size
    :raises NotImplementedError: if the observation layout of the env is unknown
    """
    from gymnasium.envs.mujoco import (
        ant_v5,
        half_cheetah_v5,
        hopper_v5,
        humanoid_v5,
        inverted_double_pendulum_v5,
        inverted_pendulum_v5,
        reacher_v5,
        swimmer_v5,
        walker2d_v5,
    )

    base = env.unwrapped
    name = base.spec.id if base.spec is not None else type(base).__name__
    model = getattr(base, "model", None)
    if model is None:
        raise NotImplementedError(f"Velocity masking not implemented for {name}: not a MuJoCo env")
    nq, nv, nbody = int(model.nq), int(model.nv), int(model.nbody)

    layout: list[tuple[str, int]]
    if isinstance(base, half_cheetah_v5.HalfCheetahEnv | hopper_v5.HopperEnv | walker2d_v5.Walker2dEnv):
        layout = [("qpos", nq - _skipped_qpos(base)), ("qvel", nv)]
    elif isinstance(base, swimmer_v5.SwimmerEnv):
        layout = [("qpos", nq - _skipped_qpos(base)), ("qvel", nv)]
    elif isinstance(base, ant_v5.AntEnv):
        layout = [
            ("qpos", nq - _skipped_qpos(base)),
            ("qvel", nv),
            ("cfrc_ext", 6 * (nbody - 1) * _included(base, "cfrc_ext")),
        ]
    elif isinstance(base, humanoid_v5.HumanoidEnv):
        layout = [
            ("qpos", nq - _skipped_qpos(base)),
            ("qvel", nv),
            ("cinert", 10 * (nbody - 1) * _included(base, "cinert")),
            ("cvel", 6 * (nbody - 1) * _included(base, "cvel")),
            ("qfrc_actuator", (nv - 6) * _included(base, "qfrc_actuator")),
            ("cfrc_ext", 6 * (nbody - 1) * _included(base, "cfrc_ext")),
        ]
    elif isinstance(base, inverted_pendulum_v5.InvertedPendulumEnv):
        layout = [("qpos", nq), ("qvel", nv)]
    elif isinstance(base, inverted_double_pendulum_v5.InvertedDoublePendulumEnv):
        layout = [("cart_pos", 1), ("sin_qpos", nq - 1), ("cos_qpos", nq - 1), ("qvel", nv), ("qfrc_constraint", 1)]
    elif isinstance(base, reacher_v5.ReacherEnv):
        layout = [("cos_qpos", 2), ("sin_qpos", 2), ("target_pos", nq - 2), ("qvel", 2), ("fingertip_to_target", 2)]
    else:
        raise NotImplementedError(
            f"Velocity masking not implemented for {name} ({type(base).__name__}): unknown observation layout. "
            f"Supported: {', '.join(NO_VEL_MUJOCO_ENVS)}"
        )

    layout = [(key, size) for key, size in layout if size > 0]
    obs_size = int(np.prod(base.observation_space.shape))  # type: ignore[arg-type]
    if sum(size for _, size in layout) != obs_size:
        raise NotImplementedError(f"Unexpected observation size {obs_size} for {name}, layout {layout}")
    # Cross-check with the env's own description when available
    structure = getattr(base, "observation_structure", None)
    if structure is not None:
        for key, size in layout:
            if key in structure and structure[key] != size:
                raise NotImplementedError(f"Layout mismatch for {name}: {key} {size} != {structure[key]}")
    return layout


def segment_indices(env: gym.Env, terms: Sequence[str]) -> np.ndarray:
    """
    Indices of the flat observation that belong to the given segments (see :func:`observation_layout`).

    :param env: A (possibly wrapped) Gymnasium MuJoCo ``v5`` environment
    :param terms: Names of the segments, e.g. ``("qvel", "cvel")``
    :return: Sorted array of indices
    """
    indices: list[int] = []
    offset = 0
    for key, size in observation_layout(env):
        if key in terms:
            indices.extend(range(offset, offset + size))
        offset += size
    return np.array(indices, dtype=np.int64)


def velocity_mask(env: gym.Env, mask_terms: Sequence[str] = DEFAULT_MASKED_TERMS) -> np.ndarray:
    """
    Compute the 0/1 observation mask that removes velocities.

    :param env: A (possibly wrapped) Gymnasium MuJoCo ``v5`` environment
    :param mask_terms: Names of the observation segments to mask (see :func:`observation_layout`)
    :return: Mask with the shape of the observation, 0 at the masked entries, 1 elsewhere
    """
    unknown = set(mask_terms) - set(ALL_TERMS)
    if unknown:
        raise ValueError(f"Unknown observation terms {sorted(unknown)}, known: {ALL_TERMS}")
    mask: np.ndarray = np.ones(env.observation_space.shape, dtype=env.observation_space.dtype)  # type: ignore[arg-type,type-var]
    mask[segment_indices(env, mask_terms)] = 0.0
    return mask


class MujocoMaskVelocityWrapper(gym.ObservationWrapper):
    """
    Observation wrapper that zeroes the velocity entries of a Gymnasium MuJoCo ``v5`` env
    (observation multiplied by a 0/1 mask, as :class:`rl_zoo3.wrappers.MaskVelocityWrapper`).

    :param env: Gymnasium MuJoCo ``v5`` environment
    :param mask_terms: Names of the observation segments to mask (see :func:`observation_layout`),
        defaults to :data:`DEFAULT_MASKED_TERMS` (``qvel`` and ``cvel``)
    """

    def __init__(self, env: gym.Env, mask_terms: Sequence[str] = DEFAULT_MASKED_TERMS):
        super().__init__(env)
        self.mask_terms = tuple(mask_terms)
        self.mask = velocity_mask(env, self.mask_terms)
        self.masked_indices = np.flatnonzero(self.mask == 0)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return observation * self.mask


def make_no_vel_env(env_id: str, mask_terms: Sequence[str] = DEFAULT_MASKED_TERMS, **kwargs: Any) -> gym.Env:
    """
    Create a masked-velocity variant of a Gymnasium MuJoCo ``v5`` env (entry point of the ``<Name>NoVel-v5`` ids).

    :param env_id: Id of the original env, e.g. ``"HalfCheetah-v5"``
    :param mask_terms: Names of the observation segments to mask (see :func:`observation_layout`)
    :param kwargs: Passed to ``gym.make(env_id, ...)`` (e.g. ``render_mode``, ``exclude_current_positions_from_observation``)
    :return: The wrapped env
    """
    env = gym.make(env_id, **kwargs)
    return MujocoMaskVelocityWrapper(env, mask_terms=mask_terms)


def register_no_vel_envs() -> list[str]:
    """
    Register ``<Name>NoVel-v5`` for each env in :data:`NO_VEL_MUJOCO_ENVS` (idempotent).

    :return: The list of ids (registered now or before)
    """
    ids = []
    for env_id in NO_VEL_MUJOCO_ENVS:
        new_id = _no_vel_id(env_id)
        if new_id not in gym.registry:
            register(id=new_id, entry_point="sb3_epr.wrappers.pomdp:make_no_vel_env", kwargs={"env_id": env_id})
        ids.append(new_id)
    return ids


class MaskVelocityWrapper(gym.ObservationWrapper):
    """
    Zero the velocity entries of a classic-control env (the observation multiplied by a 0/1 mask), like
    :class:`rl_zoo3.wrappers.MaskVelocityWrapper`, whose indices it uses (:data:`CLASSIC_VELOCITY_INDICES`).

    :param env: One of the envs of :data:`CLASSIC_VELOCITY_INDICES`
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        spec = env.unwrapped.spec
        env_id = spec.id if spec is not None else None
        if env_id not in CLASSIC_VELOCITY_INDICES:
            raise NotImplementedError(
                f"Velocity masking is not implemented for {env_id}: expected one of {sorted(CLASSIC_VELOCITY_INDICES)}"
            )
        self.mask = np.ones_like(env.observation_space.sample())
        self.mask[list(CLASSIC_VELOCITY_INDICES[env_id])] = 0
        self.masked_indices = np.flatnonzero(self.mask == 0)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return observation * self.mask


def make_classic_no_vel_env(env_id: str, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """
    Create a masked-velocity classic-control env (entry point of ``PendulumNoVel-v1``, ``CartPoleNoVel-v1``, ...).

    :param env_id: Id of the original env, e.g. ``"Pendulum-v1"``
    :param render_mode: Render mode of the original env
    :param kwargs: Passed to ``gym.make(env_id, ...)``
    :return: The wrapped env
    """
    return MaskVelocityWrapper(gym.make(env_id, render_mode=render_mode, **kwargs))


def register_classic_no_vel_envs() -> list[str]:
    """
    Register rl-zoo3's classic ``NoVel`` ids (``PendulumNoVel-v1``, ...) for :data:`CLASSIC_VELOCITY_INDICES`,
    without importing rl-zoo3 (idempotent; an id already registered, by rl-zoo3 or before, is left as it is).

    :return: The list of ids (registered now or before)
    """
    ids = []
    for env_id in CLASSIC_VELOCITY_INDICES:
        new_id = _no_vel_id(env_id)
        if new_id not in gym.registry:
            register(id=new_id, entry_point="sb3_epr.wrappers.pomdp:make_classic_no_vel_env", kwargs={"env_id": env_id})
        ids.append(new_id)
    return ids
