"""
DeepMind Control Suite tasks (through Shimmy's ``DmControlCompatibilityV0``) as flat ``Box(float32)`` Gymnasium envs.

Naming scheme (all ``-v0``, the Shimmy version):

- ``DMC-<domain>-<task>-v0``: dense reward, e.g. ``DMC-cheetah-run-v0`` (wraps ``dm_control/cheetah-run-v0``)
- ``DMC-<domain>-<task>-sparse-v0``: reward set to 0 when below a threshold (kwarg ``sparse_threshold``,
  default :data:`DEFAULT_SPARSE_THRESHOLD`), unchanged otherwise, e.g. ``DMC-cheetah-run-sparse-v0``
- ``DMC-<domain>-<task>-pomdp-v0``: the last 3 dimensions of the flattened observation are zeroed,
  e.g. ``DMC-cheetah-run-pomdp-v0``

Observation: the dm_control observation dict is flattened with :class:`gymnasium.wrappers.FlattenObservation`
(Gymnasium's ``Dict`` space sorts its keys, so the keys are concatenated in alphabetical order), then cast to
``float32`` with :class:`gymnasium.wrappers.DtypeObservation`. Episodes last 1000 steps (dm_control's own time limit,
reported as ``truncated``).

Flattened layouts (key: size) of the POMDP tasks; in each case the last 3 dimensions are the last 3 entries of the
``velocity`` key (``physics.velocity()``, i.e. ``qvel``):

- cheetah-run: ``position`` (8), ``velocity`` (9); masked: joint velocities of ``fthigh``, ``fshin``, ``ffoot``
- walker-run / walker-walk: ``height`` (1), ``orientations`` (14), ``velocity`` (9);
  masked: ``left_hip``, ``left_knee``, ``left_ankle`` joint velocities
- humanoid-run: ``com_velocity`` (3), ``extremities`` (12), ``head_height`` (1), ``joint_angles`` (21),
  ``torso_vertical`` (3), ``velocity`` (27); masked: ``left_shoulder1``, ``left_shoulder2``, ``left_elbow``
  joint velocities (``com_velocity`` and the other velocities stay visible, as in the paper's setting)

The same 3 dims would be the last ones with dm_control's own key order (``velocity`` is last there too).
"""

import functools
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import register
from gymnasium.wrappers import DtypeObservation, FlattenObservation, TransformReward

from sb3_epr.wrappers.extras import choose_mujoco_gl, import_extra

# ``<domain>-<task>`` of the registered dense tasks
DMC_TASKS: tuple[str, ...] = (
    "cheetah-run",
    "walker-run",
    "walker-walk",
    "humanoid-run",
    "cartpole-swingup",
    "cartpole-balance",
    "reacher-easy",
    "finger-spin",
    "pendulum-swingup",
    "ball_in_cup-catch",
)
# Tasks with a sparse variant
DMC_SPARSE_TASKS: tuple[str, ...] = ("cheetah-run", "walker-run")
# Tasks with a POMDP variant (last 3 velocity dims masked)
DMC_POMDP_TASKS: tuple[str, ...] = ("cheetah-run", "walker-run", "walker-walk", "humanoid-run")
# Default reward threshold of the sparse variants (dm_control rewards are in [0, 1])
DEFAULT_SPARSE_THRESHOLD: float = 0.5
# Number of (trailing) observation dims masked by the POMDP variants
POMDP_NUM_MASKED: int = 3


def dmc_env_id(domain_task: str, variant: str | None = None) -> str:
    """
    Id of a registered DMC env.

    :param domain_task: ``"<domain>-<task>"``, e.g. ``"cheetah-run"``
    :param variant: ``None`` (dense), ``"sparse"`` or ``"pomdp"``
    :return: e.g. ``"DMC-cheetah-run-sparse-v0"``
    """
    if variant is None:
        return f"DMC-{domain_task}-v0"
    if variant not in ("sparse", "pomdp"):
        raise ValueError(f"Unknown variant {variant!r}, expected None, 'sparse' or 'pomdp'")
    return f"DMC-{domain_task}-{variant}-v0"


def sparsify_reward(reward: SupportsFloat, threshold: float) -> float:
    """
    Sparse reward: 0 when ``reward < threshold``, the reward unchanged otherwise.

    :param reward: Dense reward
    :param threshold: Reward threshold
    :return: The sparse reward
    """
    reward = float(reward)
    return reward if reward >= threshold else 0.0


def flat_observation_layout(observation_space: spaces.Dict) -> list[tuple[str, int]]:
    """
    Ordered ``(key, size)`` pairs of a flattened dm_control ``Dict`` observation space.

    :param observation_space: The ``Dict`` observation space of the Shimmy env
    :return: The layout, in the order used by :class:`gymnasium.wrappers.FlattenObservation`
    """
    return [(key, int(spaces.flatdim(space))) for key, space in observation_space.spaces.items()]


class MaskLastDimsWrapper(gym.ObservationWrapper):
    """
    Zero the last ``num_masked`` dimensions of a flat ``Box`` observation (multiplication by a 0/1 mask).

    :param env: Environment with a 1D ``Box`` observation space
    :param num_masked: Number of trailing dimensions to mask
    """

    def __init__(self, env: gym.Env, num_masked: int = POMDP_NUM_MASKED):
        super().__init__(env)
        assert isinstance(env.observation_space, spaces.Box) and len(env.observation_space.shape) == 1
        assert 0 < num_masked <= env.observation_space.shape[0]
        self.mask = np.ones(env.observation_space.shape, dtype=env.observation_space.dtype)
        self.mask[-num_masked:] = 0
        self.masked_indices = np.flatnonzero(self.mask == 0)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return observation * self.mask


def make_dmc_env(
    domain_task: str,
    sparse_threshold: float | None = None,
    pomdp: bool = False,
    render_mode: str | None = None,
    **kwargs: Any,
) -> gym.Env:
    """
    Create a flattened float32 DM Control env (entry point of the ``DMC-*`` ids).

    :param domain_task: ``"<domain>-<task>"`` of the Shimmy id ``dm_control/<domain>-<task>-v0``
    :param sparse_threshold: If not None, rewards below this threshold are set to 0
        (rewards greater or equal are unchanged)
    :param pomdp: Whether to zero the last :data:`POMDP_NUM_MASKED` dims of the flat observation;
        they must be part of the ``velocity`` key
    :param render_mode: Render mode passed to Shimmy (``None`` or ``"rgb_array"``)
    :param kwargs: Other kwargs for ``gym.make("dm_control/...")`` (e.g. ``task_kwargs``, ``render_kwargs``)
    :return: The env
    :raises ImportError: naming the ``dmc`` extra when Shimmy or dm_control is not installed
    """
    # dm_control picks its OpenGL backend when it is imported: MUJOCO_GL=egl unless the user set it
    choose_mujoco_gl()
    shimmy = import_extra("shimmy", f"DMC {domain_task}")
    import_extra("dm_control", f"DMC {domain_task}")
    gym.register_envs(shimmy)
    env = gym.make(f"dm_control/{domain_task}-v0", render_mode=render_mode, **kwargs)
    assert isinstance(env.observation_space, spaces.Dict)
    layout = flat_observation_layout(env.observation_space)
    env = FlattenObservation(env)
    env = DtypeObservation(env, np.float32)
    if pomdp:
        last_key, last_size = layout[-1]
        if last_key != "velocity" or last_size < POMDP_NUM_MASKED:
            raise ValueError(
                f"POMDP variant of {domain_task}: the last {POMDP_NUM_MASKED} flat dims are not velocities (layout {layout})"
            )
        env = MaskLastDimsWrapper(env, POMDP_NUM_MASKED)
    if sparse_threshold is not None:
        env = TransformReward(env, functools.partial(sparsify_reward, threshold=float(sparse_threshold)))
    else:
        # Shimmy returns an int 0 when dm_control's reward is None/0
        env = TransformReward(env, float)
    return env


def register_dmc_envs() -> list[str]:
    """
    Register the ``DMC-*`` ids (idempotent): dense for :data:`DMC_TASKS`, sparse for :data:`DMC_SPARSE_TASKS`,
    POMDP for :data:`DMC_POMDP_TASKS`. Shimmy is only imported when an env is created.

    :return: The list of ids (registered now or before)
    """
    entries: list[tuple[str, dict[str, Any]]] = []
    for task in DMC_TASKS:
        entries.append((dmc_env_id(task), {"domain_task": task}))
    for task in DMC_SPARSE_TASKS:
        entries.append((dmc_env_id(task, "sparse"), {"domain_task": task, "sparse_threshold": DEFAULT_SPARSE_THRESHOLD}))
    for task in DMC_POMDP_TASKS:
        entries.append((dmc_env_id(task, "pomdp"), {"domain_task": task, "pomdp": True}))
    ids = []
    for env_id, kwargs in entries:
        if env_id not in gym.registry:
            register(id=env_id, entry_point="sb3_epr.wrappers.dmc:make_dmc_env", kwargs=kwargs)
        ids.append(env_id)
    return ids
