"""
Image-based goal-reaching envs: Gymnasium-Robotics ``FetchReach-v4`` and Meta-World ``reach-v3``.

Each step the env is rendered once (offscreen, fixed camera, ``width`` x ``height``
set at construction, no resizing) with :class:`gymnasium.wrappers.AddRenderObservation`, and the frame is returned
channel-first ``uint8``:

- ``FetchReachPixels-v4`` / ``MetaWorldReachPixels-v3``: ``Dict({"image": Box(0, 255, (3, H, W), uint8),
  "goal": Box(-inf, inf, (3,), float32)})`` (for ``MultiInputPolicy``)
- ``FetchReachPixelsImage-v4`` / ``MetaWorldReachPixelsImage-v3``: ``Box(0, 255, (3, H, W), uint8)`` (``CnnPolicy``)

The OpenGL backend is chosen when the env is made (:func:`sb3_epr.wrappers.extras.choose_mujoco_gl`):
``MUJOCO_GL`` as the user set it, ``egl`` (headless) if unset. Importing ``sb3_epr`` leaves ``MUJOCO_GL`` alone.

The default size is 84x84 (``gym.make(env_id, width=32, height=32)`` to change it).

``info["goal_distance"]`` (after ``reset()`` and each ``step()``) is the Euclidean distance between the gripper
and the goal, computed from the simulator state: FetchReach: ``robot0:grip`` site position vs ``env.goal``
(= ``||achieved_goal - desired_goal||``); Meta-World: ``tcp_center`` (between the fingers) vs the ``goal`` site
(the sampled target). ``info["min_goal_distance"]`` is the minimum of ``goal_distance`` since the last reset (the
paper's metric is its value at the end of the episode).

The returned env is a :class:`PixelGoalEnv` (a plain ``gym.Env`` holding the wrapper stack in ``.env``, with the
simulator env in ``.base_env``), not a wrapper, so that it is not detected as a goal-conditioned env.

By default (``fast_render=True``) multisampling, shadows and reflections are disabled, which makes software
(CPU) rendering several times faster (see ``benchmarks/render_speed.py``).

The Meta-World corner cameras render upside down, the frames are flipped vertically (``flip_vertical=True``).
"""

from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import register
from gymnasium.wrappers import AddRenderObservation

from sb3_epr.wrappers.extras import choose_mujoco_gl, import_extra

DEFAULT_IMAGE_SIZE: int = 84
# Closer view than Gymnasium-Robotics' default one (distance 2.5), so that the arm is visible at 84x84
FETCH_CAMERA_CONFIG: dict[str, Any] = {
    "distance": 1.6,
    "azimuth": 150.0,
    "elevation": -25.0,
    "lookat": np.array([1.3, 0.75, 0.65]),
}
METAWORLD_CAMERA: str = "corner2"


def fetch_goal(env: gym.Env) -> np.ndarray:
    """
    :param env: (wrapped) Gymnasium-Robotics Fetch env
    :return: The goal position (3,)
    """
    base: Any = env.unwrapped
    return np.asarray(base.goal, dtype=np.float64).copy()


def fetch_gripper_position(env: gym.Env) -> np.ndarray:
    """
    :param env: (wrapped) Gymnasium-Robotics Fetch env
    :return: The gripper (``robot0:grip`` site) position (3,), i.e. ``achieved_goal`` for FetchReach
    """
    base: Any = env.unwrapped
    return np.asarray(base.data.site("robot0:grip").xpos, dtype=np.float64).copy()  # MuJoCo's named access


def metaworld_goal(env: gym.Env) -> np.ndarray:
    """
    :param env: (wrapped) Meta-World env
    :return: The target position (3,): the ``goal`` site, which Meta-World moves to the sampled target at reset
    """
    base: Any = env.unwrapped
    return np.asarray(base.data.site("goal").xpos, dtype=np.float64).copy()  # MuJoCo's named access


def metaworld_hand_position(env: gym.Env) -> np.ndarray:
    """
    :param env: (wrapped) Meta-World env
    :return: The tool center point (between the two fingers) position (3,)
    """
    base: Any = env.unwrapped
    return np.asarray(base.tcp_center, dtype=np.float64).copy()


class GoalDistanceInfo(gym.Wrapper):
    """
    Add ``info["goal_distance"]`` (gripper-goal Euclidean distance) and ``info["min_goal_distance"]``
    (minimum since the last reset) after ``reset()`` and each ``step()``.

    :param env: Environment
    :param position_fn: Function of the env returning the gripper/hand position
    :param goal_fn: Function of the env returning the goal position
    """

    def __init__(
        self,
        env: gym.Env,
        position_fn: Callable[[gym.Env], np.ndarray],
        goal_fn: Callable[[gym.Env], np.ndarray],
    ):
        super().__init__(env)
        self.position_fn = position_fn
        self.goal_fn = goal_fn
        self.min_goal_distance = np.inf

    def goal_distance(self) -> float:
        """
        :return: The current distance between the gripper and the goal
        """
        return float(np.linalg.norm(self.position_fn(self.env) - self.goal_fn(self.env)))

    def _add_info(self, info: dict[str, Any]) -> dict[str, Any]:
        distance = self.goal_distance()
        self.min_goal_distance = min(self.min_goal_distance, distance)
        info = dict(info)
        info["goal_distance"] = distance
        info["min_goal_distance"] = self.min_goal_distance
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.min_goal_distance = np.inf
        return obs, self._add_info(info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._add_info(info)


class GoalImageObservation(gym.ObservationWrapper):
    """
    Turn the output of :class:`gymnasium.wrappers.AddRenderObservation` (frame ``(H, W, 3)``) into a channel-first
    ``uint8`` image, plus the goal position when ``image_only=False``.

    :param env: Env wrapped with ``AddRenderObservation`` (``render_only=image_only``)
    :param goal_fn: Function of the env returning the goal position (3,)
    :param image_only: If True, the observation is the image ``Box(0, 255, (3, H, W), uint8)`` only,
        otherwise ``Dict({"image": ..., "goal": Box(float32, (3,))})``
    :param flip_vertical: Flip the frames vertically (for cameras that render upside down)
    :param render_key: Key of the frame in the ``AddRenderObservation`` dict (when ``image_only=False``)
    """

    def __init__(
        self,
        env: gym.Env,
        goal_fn: Callable[[gym.Env], np.ndarray],
        image_only: bool = False,
        flip_vertical: bool = False,
        render_key: str = "pixels",
    ):
        super().__init__(env)
        self.goal_fn = goal_fn
        self.image_only = image_only
        self.flip_vertical = flip_vertical
        self.render_key = render_key
        frame_space = env.observation_space if image_only else env.observation_space[render_key]  # type: ignore[index]
        height, width, channels = frame_space.shape  # type: ignore[misc]
        image_space = spaces.Box(low=0, high=255, shape=(channels, height, width), dtype=np.uint8)
        if image_only:
            self.observation_space = image_space
        else:
            goal_space = spaces.Box(low=-np.inf, high=np.inf, shape=(3,), dtype=np.float32)
            self.observation_space = spaces.Dict({"image": image_space, "goal": goal_space})

    def _image(self, frame: np.ndarray) -> np.ndarray:
        if self.flip_vertical:
            frame = frame[::-1]
        return np.ascontiguousarray(np.transpose(frame, (2, 0, 1)), dtype=np.uint8)

    def observation(self, observation: Any) -> Any:
        if self.image_only:
            return self._image(observation)
        return {
            "image": self._image(observation[self.render_key]),
            "goal": np.asarray(self.goal_fn(self.env), dtype=np.float32),
        }


class PixelGoalEnv(gym.Env):
    """
    Standalone env around a pixel wrapper stack (composition, not a :class:`gymnasium.Wrapper`): ``env.unwrapped``
    is this object, so the pixel env is not mistaken for a goal-conditioned env (Gymnasium-Robotics' ``compute_reward``
    would make SB3's ``check_env``/HER expect ``achieved_goal``/``desired_goal`` keys).

    :param env: The wrapped env (output of the pixel wrappers)
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, env: gym.Env):
        super().__init__()
        self.env = env
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.render_mode = "rgb_array"
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": env.metadata.get("render_fps")}

    @property
    def base_env(self) -> gym.Env:
        """
        :return: The underlying simulator env (``MujocoFetchReachEnv``, ``SawyerReachEnvV3``, ...)
        """
        return self.env.unwrapped

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        # FetchReach returns a numpy float32 reward, Meta-World numpy bools for termination
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> Any:
        """
        :return: The last ``(H, W, 3)`` frame rendered by the underlying env
        """
        return self.env.render()

    def close(self) -> None:
        self.env.close()
        super().close()


class CurrentContextRender(gym.Wrapper):
    """
    Make this env's OpenGL context current before each ``render()``.

    Gymnasium's offscreen viewer makes its context current only when it is created, and freeing a viewer releases
    the current context. With several MuJoCo envs in one process (an env and its eval env, or consecutive tests),
    an env would otherwise render into another env's context, or into none: black frames.

    :param env: (wrapped) Gymnasium MuJoCo env rendering with ``env.unwrapped.mujoco_renderer``
    """

    def render(self) -> Any:
        renderer = getattr(self.env.unwrapped, "mujoco_renderer", None)
        if renderer is not None:
            renderer._get_viewer("rgb_array").make_context_current()
        return self.env.render()


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"Pixel envs render offscreen, render_mode must be None or 'rgb_array', got {render_mode!r}")


def set_fast_rendering(env: gym.Env) -> None:
    """
    Cheaper offscreen rendering for CPU (software OpenGL): no multisampling, no shadows, no reflections.
    Must be called before the first ``render()`` (multisampling is fixed when the OpenGL context is created).

    :param env: (wrapped) Gymnasium MuJoCo env (``MujocoRenderer`` in ``env.unwrapped.mujoco_renderer``)
    """
    import mujoco

    base: Any = env.unwrapped
    base.model.vis.quality.offsamples = 0
    viewer = base.mujoco_renderer._get_viewer("rgb_array")
    viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


def _wrap_pixels(
    env: gym.Env,
    position_fn: Callable[[gym.Env], np.ndarray],
    goal_fn: Callable[[gym.Env], np.ndarray],
    image_only: bool,
    flip_vertical: bool,
    fast_render: bool,
) -> gym.Env:
    if fast_render:
        set_fast_rendering(env)
    env = CurrentContextRender(env)
    env = GoalDistanceInfo(env, position_fn=position_fn, goal_fn=goal_fn)
    env = AddRenderObservation(env, render_only=image_only, render_key="pixels")
    env = GoalImageObservation(env, goal_fn=goal_fn, image_only=image_only, flip_vertical=flip_vertical)
    return PixelGoalEnv(env)


def make_fetch_reach_pixels_env(
    width: int = DEFAULT_IMAGE_SIZE,
    height: int = DEFAULT_IMAGE_SIZE,
    image_only: bool = False,
    camera_config: dict[str, Any] | None = None,
    fast_render: bool = True,
    render_mode: str | None = None,
    **kwargs: Any,
) -> gym.Env:
    """
    Pixel ``FetchReach-v4`` (entry point of ``FetchReachPixels-v4`` and ``FetchReachPixelsImage-v4``).

    :param width: Image width
    :param height: Image height
    :param image_only: Image-only observation (``Box``) instead of ``Dict(image, goal)``
    :param camera_config: MuJoCo free-camera config (distance, azimuth, elevation, lookat),
        defaults to :data:`FETCH_CAMERA_CONFIG`
    :param fast_render: Disable multisampling, shadows and reflections (see :func:`set_fast_rendering`)
    :param render_mode: Only ``None``/``"rgb_array"`` (the env always renders offscreen)
    :param kwargs: Other kwargs for ``gym.make("FetchReach-v4")`` (e.g. ``reward_type="dense"``)
    :return: The env
    """
    _check_render_mode(render_mode)
    choose_mujoco_gl()
    gymnasium_robotics = import_extra("gymnasium_robotics", "FetchReachPixels")
    gym.register_envs(gymnasium_robotics)
    env = gym.make(
        "FetchReach-v4",
        render_mode="rgb_array",
        width=width,
        height=height,
        default_camera_config=FETCH_CAMERA_CONFIG if camera_config is None else camera_config,
        **kwargs,
    )
    return _wrap_pixels(
        env, fetch_gripper_position, fetch_goal, image_only=image_only, flip_vertical=False, fast_render=fast_render
    )


def make_metaworld_pixels_env(
    env_name: str = "reach-v3",
    width: int = DEFAULT_IMAGE_SIZE,
    height: int = DEFAULT_IMAGE_SIZE,
    image_only: bool = False,
    camera_name: str = METAWORLD_CAMERA,
    flip_vertical: bool = True,
    seed: int | None = None,
    fast_render: bool = True,
    render_mode: str | None = None,
    **kwargs: Any,
) -> gym.Env:
    """
    Pixel Meta-World task (entry point of ``MetaWorldReachPixels-v3`` and ``MetaWorldReachPixelsImage-v3``),
    created with ``gym.make("Meta-World/MT1", env_name=env_name, ...)``: a new goal is sampled at each reset
    among the MT1 tasks (500 steps per episode). The goal distance is the hand (tcp) to goal-site distance.

    :param env_name: Meta-World v3 task name
    :param width: Image width
    :param height: Image height
    :param image_only: Image-only observation (``Box``) instead of ``Dict(image, goal)``
    :param camera_name: Meta-World camera (``corner``, ``corner2``, ``corner3``, ``topview``, ``behindGripper``...)
    :param flip_vertical: Flip the frames vertically (the corner cameras render upside down)
    :param seed: Seed of the MT1 benchmark (task sampling)
    :param fast_render: Disable multisampling, shadows and reflections (see :func:`set_fast_rendering`)
    :param render_mode: Only ``None``/``"rgb_array"`` (the env always renders offscreen)
    :param kwargs: Other kwargs for ``gym.make("Meta-World/MT1", ...)``
    :return: The env
    """
    _check_render_mode(render_mode)
    choose_mujoco_gl()
    import_extra("metaworld", "MetaWorldReachPixels")  # registers Meta-World/MT1

    env = gym.make(
        "Meta-World/MT1",
        env_name=env_name,
        render_mode="rgb_array",
        width=width,
        height=height,
        camera_name=camera_name,
        seed=seed,
        # Meta-World's own observation is outside its declared bounds (it is not used here)
        disable_env_checker=True,
        **kwargs,
    )
    return _wrap_pixels(
        env,
        metaworld_hand_position,
        metaworld_goal,
        image_only=image_only,
        flip_vertical=flip_vertical,
        fast_render=fast_render,
    )


PIXEL_ENVS: dict[str, tuple[str, dict[str, Any]]] = {
    "FetchReachPixels-v4": ("make_fetch_reach_pixels_env", {"image_only": False}),
    "FetchReachPixelsImage-v4": ("make_fetch_reach_pixels_env", {"image_only": True}),
    "MetaWorldReachPixels-v3": ("make_metaworld_pixels_env", {"env_name": "reach-v3", "image_only": False}),
    "MetaWorldReachPixelsImage-v3": ("make_metaworld_pixels_env", {"env_name": "reach-v3", "image_only": True}),
}


def register_pixel_envs() -> list[str]:
    """
    Register the pixel env ids of :data:`PIXEL_ENVS` (idempotent).
    Gymnasium-Robotics and Meta-World are only imported when an env is created.

    :return: The list of ids (registered now or before)
    """
    for env_id, (factory, kwargs) in PIXEL_ENVS.items():
        if env_id not in gym.registry:
            register(id=env_id, entry_point=f"sb3_epr.wrappers.pixels:{factory}", kwargs=dict(kwargs))
    return list(PIXEL_ENVS)
