"""Tests of the masked-velocity MuJoCo POMDPs (``<Name>NoVel-v5``)."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from sb3_epr.wrappers import MujocoMaskVelocityWrapper, observation_layout, register_envs, velocity_mask
from sb3_epr.wrappers.pomdp import NO_VEL_MUJOCO_ENVS, segment_indices

register_envs()

NO_VEL_IDS = [env_id.replace("-v5", "NoVel-v5") for env_id in NO_VEL_MUJOCO_ENVS]


def _raw_obs_after_set_state(base, qpos: np.ndarray, qvel: np.ndarray, post_constraint: bool = False) -> np.ndarray:
    base.set_state(qpos, qvel)  # calls mj_forward
    if post_constraint:
        # cfrc_ext is only computed by mj_step (mj_rnePostConstraint), not by mj_forward
        mujoco.mj_rnePostConstraint(base.model, base.data)
    return base._get_obs().copy()


@pytest.mark.parametrize("env_id", NO_VEL_IDS)
def test_masked_entries_are_the_velocity_dependent_ones(env_id: str) -> None:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    base = env.unwrapped
    masked = env.get_wrapper_attr("masked_indices")
    assert len(masked) > 0
    assert obs.shape == env.observation_space.shape
    np.testing.assert_array_equal(obs[masked], 0.0)

    rng = np.random.default_rng(0)
    qpos = base.data.qpos.copy()
    # absolute (small) velocities, so that the +-10 clipping of Hopper/Walker2d/InvertedDoublePendulum is inactive
    raw_0 = _raw_obs_after_set_state(base, qpos, rng.uniform(-1, 1, base.model.nv))
    raw_1 = _raw_obs_after_set_state(base, qpos, rng.uniform(-1, 1, base.model.nv))
    changed = np.flatnonzero(~np.isclose(raw_0, raw_1))
    # Exactly the masked entries depend on qvel (with qpos fixed)
    np.testing.assert_array_equal(changed, masked)

    # The wrapper zeroes them and leaves the rest untouched
    wrapper = env
    while not isinstance(wrapper, MujocoMaskVelocityWrapper):
        wrapper = wrapper.env
    wrapped = wrapper.observation(raw_1)
    np.testing.assert_array_equal(wrapped[masked], 0.0)
    keep = np.setdiff1d(np.arange(raw_1.shape[0]), masked)
    np.testing.assert_array_equal(wrapped[keep], raw_1[keep])

    # Through step(): same convention
    obs, *_ = env.step(env.action_space.sample())
    np.testing.assert_array_equal(obs[masked], 0.0)
    np.testing.assert_allclose(obs[keep], base._get_obs()[keep])
    env.close()


@pytest.mark.parametrize("env_id", ["AntNoVel-v5", "HumanoidNoVel-v5"])
def test_contact_forces_are_kept_but_velocity_dependent(env_id: str) -> None:
    """cfrc_ext is kept visible by default; once recomputed (mj_rnePostConstraint) it does depend on qvel."""
    env = gym.make(env_id)
    env.reset(seed=0)
    base = env.unwrapped
    for _ in range(30):  # fall on the floor, so that there are contacts
        base.do_simulation(np.zeros(env.action_space.shape), base.frame_skip)
    assert base.data.ncon > 0
    rng = np.random.default_rng(1)
    qpos = base.data.qpos.copy()
    raw_0 = _raw_obs_after_set_state(base, qpos, rng.uniform(-1, 1, base.model.nv), post_constraint=True)
    raw_1 = _raw_obs_after_set_state(base, qpos, rng.uniform(-1, 1, base.model.nv), post_constraint=True)
    changed = np.flatnonzero(~np.isclose(raw_0, raw_1))
    masked = env.get_wrapper_attr("masked_indices")
    cfrc_ext = segment_indices(env, ["cfrc_ext"])
    assert len(cfrc_ext) == 6 * (base.model.nbody - 1)
    # Everything that changes is either masked or a contact force
    assert set(changed) <= set(masked) | set(cfrc_ext)
    # and some contact forces do change (documented: they leak some velocity information)
    assert len(set(changed) & set(cfrc_ext)) > 0
    assert not set(cfrc_ext) & set(masked)
    # Stricter POMDP on demand
    strict = MujocoMaskVelocityWrapper(gym.make(env_id.replace("NoVel", "")), mask_terms=("qvel", "cvel", "cfrc_ext"))
    np.testing.assert_array_equal(np.sort(strict.masked_indices), np.union1d(masked, cfrc_ext))
    obs, _ = strict.reset(seed=0)
    np.testing.assert_array_equal(obs[cfrc_ext], 0.0)
    env.close()
    strict.close()


def test_humanoid_layout() -> None:
    env = gym.make("Humanoid-v5")
    layout = dict(observation_layout(env))
    structure = env.unwrapped.observation_structure
    assert layout == {key: size for key, size in structure.items() if size > 0 and key != "skipped_qpos"}
    mask = velocity_mask(env)
    n_qpos, n_qvel = layout["qpos"], layout["qvel"]
    cvel = segment_indices(env, ["cvel"])
    # qvel and cvel masked, qpos, cinert, qfrc_actuator and cfrc_ext kept
    assert np.all(mask[n_qpos : n_qpos + n_qvel] == 0)
    assert np.all(mask[cvel] == 0)
    assert int((mask == 0).sum()) == n_qvel + layout["cvel"]
    assert np.all(mask[:n_qpos] == 1)
    assert np.all(mask[segment_indices(env, ["qfrc_actuator", "cinert", "cfrc_ext"])] == 1)


def test_layout_follows_flags() -> None:
    env = gym.make("HalfCheetahNoVel-v5", exclude_current_positions_from_observation=False)
    assert env.observation_space.shape == (18,)
    np.testing.assert_array_equal(env.get_wrapper_attr("masked_indices"), np.arange(9, 18))
    env = gym.make("AntNoVel-v5", include_cfrc_ext_in_observation=False)
    assert env.observation_space.shape == (27,)
    np.testing.assert_array_equal(env.get_wrapper_attr("masked_indices"), np.arange(13, 27))


@pytest.mark.parametrize("env_id", ["Pusher-v5", "CartPole-v1"])
def test_unknown_layout_raises(env_id: str) -> None:
    with pytest.raises(NotImplementedError, match=env_id):
        MujocoMaskVelocityWrapper(gym.make(env_id))
    with pytest.raises(ValueError, match="Unknown observation terms"):
        velocity_mask(gym.make("Hopper-v5"), mask_terms=("velocity",))


def test_register_envs_idempotent() -> None:
    ids = register_envs()
    assert register_envs() == ids
    assert len(ids) == len(set(ids))
    for env_id in NO_VEL_IDS:
        assert env_id in ids
        assert gym.spec(env_id).entry_point == "sb3_epr.wrappers.pomdp:make_no_vel_env"
    # The classic NoVel ids carry rl-zoo3's names and masks: registered by sb3_epr (a string entry point) until
    # rl-zoo3 is imported and registers its own wrapper under the same id; they are not in the MuJoCo list
    assert "PendulumNoVel-v1" not in ids
    entry_point = gym.spec("PendulumNoVel-v1").entry_point
    module = entry_point if isinstance(entry_point, str) else entry_point.__module__
    assert module.startswith(("sb3_epr.wrappers", "rl_zoo3")), module
    env = gym.make("PendulumNoVel-v1")
    obs, _ = env.reset(seed=0)
    assert obs[2] == 0.0
