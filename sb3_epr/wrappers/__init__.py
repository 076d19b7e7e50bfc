"""
Environment wrappers and Gymnasium registrations for the EPR experiments.

- :mod:`sb3_epr.wrappers.pomdp`: masked-velocity MuJoCo ``v5`` POMDPs (``<Name>NoVel-v5``)
- :mod:`sb3_epr.wrappers.dmc`: DM Control tasks as flat float32 envs (``DMC-<domain>-<task>[-sparse|-pomdp]-v0``)
- :mod:`sb3_epr.wrappers.pixels`: image-based goal-reaching envs (``FetchReachPixels[Image]-v4``,
  ``MetaWorldReachPixels[Image]-v3``)

Call :func:`register_envs` (done when importing ``sb3_epr``) to register all the ids. Registration is cheap:
the heavy dependencies (Shimmy/dm_control, Gymnasium-Robotics, Meta-World) are only imported when an env is made,
and an env whose extra is not installed raises an ``ImportError`` naming the extra (``pip install "sb3_epr[dmc]"``).
Nothing here imports rl-zoo3 or changes ``os.environ``.
"""

from sb3_epr.wrappers.dmc import MaskLastDimsWrapper, make_dmc_env, register_dmc_envs
from sb3_epr.wrappers.pixels import (
    GoalDistanceInfo,
    GoalImageObservation,
    PixelGoalEnv,
    make_fetch_reach_pixels_env,
    make_metaworld_pixels_env,
    register_pixel_envs,
)
from sb3_epr.wrappers.pomdp import (
    MaskVelocityWrapper,
    MujocoMaskVelocityWrapper,
    make_no_vel_env,
    make_classic_no_vel_env,
    observation_layout,
    register_classic_no_vel_envs,
    register_no_vel_envs,
    velocity_mask,
)


def register_envs(include_zoo: bool = True) -> list[str]:
    """
    Register all the env ids of this package (idempotent, safe to call several times).

    :param include_zoo: Also register rl-zoo3's classic-control ``NoVel`` ids (``PendulumNoVel-v1``,
        ``CartPoleNoVel-v1``, ...), with this package's own copy of rl-zoo3's masks (rl-zoo3 is not imported,
        see :func:`register_classic_no_vel_envs`). They are not in the returned list.
    :return: The ids of this package's own env families (``<Name>NoVel-v5``, ``DMC-*``, the pixel ids)
    """
    if include_zoo:
        register_classic_no_vel_envs()
    return register_no_vel_envs() + register_dmc_envs() + register_pixel_envs()


__all__ = [
    "GoalDistanceInfo",
    "GoalImageObservation",
    "MaskLastDimsWrapper",
    "MaskVelocityWrapper",
    "MujocoMaskVelocityWrapper",
    "PixelGoalEnv",
    "make_classic_no_vel_env",
    "make_dmc_env",
    "make_fetch_reach_pixels_env",
    "make_metaworld_pixels_env",
    "make_no_vel_env",
    "observation_layout",
    "register_classic_no_vel_envs",
    "register_dmc_envs",
    "register_envs",
    "register_no_vel_envs",
    "register_pixel_envs",
    "velocity_mask",
]
