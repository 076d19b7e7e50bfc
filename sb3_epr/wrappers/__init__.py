"""
Environment wrappers and Gymnasium registrations for the EPR experiments.

- :mod:`sb3_epr.wrappers.pomdp`: masked-velocity MuJoCo ``v5`` POMDPs (``<Name>NoVel-v5``)
- :mod:`sb3_epr.wrappers.dmc`: DM Control tasks as flat float32 envs (``DMC-<domain>-<task>[-sparse|-pomdp]-v0``)
- :mod:`sb3_epr.wrappers.pixels`: image-based goal-reaching envs (``FetchReachPixels[Image]-v4``,
  ``MetaWorldReachPixels[Image]-v3``)

Call :func:`register_envs` (done when importing ``sb3_epr``) to register all the ids. Registration is cheap:
the heavy dependencies (Shimmy/dm_control, Gymnasium-Robotics, Meta-World) are only imported when an env is made.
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
    MujocoMaskVelocityWrapper,
    make_no_vel_env,
    observation_layout,
    register_no_vel_envs,
    velocity_mask,
)


def register_envs(include_zoo: bool = True) -> list[str]:
    """
    Register all the env ids of this package (idempotent, safe to call several times).

    :param include_zoo: Also import ``rl_zoo3.import_envs`` (if RL Zoo is installed), which registers
        the classic-control ``NoVel`` envs (``PendulumNoVel-v1``, ``CartPoleNoVel-v1``, ...).
        Those are not re-registered here.
    :return: The ids registered by this package (not including RL Zoo's)
    """
    if include_zoo:
        try:
            import rl_zoo3.import_envs  # noqa: F401
        except ImportError:
            pass
    return register_no_vel_envs() + register_dmc_envs() + register_pixel_envs()


__all__ = [
    "GoalDistanceInfo",
    "GoalImageObservation",
    "MaskLastDimsWrapper",
    "MujocoMaskVelocityWrapper",
    "PixelGoalEnv",
    "make_dmc_env",
    "make_fetch_reach_pixels_env",
    "make_metaworld_pixels_env",
    "make_no_vel_env",
    "observation_layout",
    "register_dmc_envs",
    "register_envs",
    "register_no_vel_envs",
    "register_pixel_envs",
    "velocity_mask",
]
