"""What a user meets after ``pip install sb3_epr``: a clean import, the classic NoVel ids without rl-zoo3, the shipped
zoo configs found by name, and an error naming the extra of an env family that is not installed."""

import json
import os
import pathlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import rl_zoo3.wrappers

from sb3_epr import zoo
from sb3_epr.wrappers.pomdp import CLASSIC_VELOCITY_INDICES, make_classic_no_vel_env

ROOT = pathlib.Path(__file__).resolve().parent.parent
# optional packages that `import sb3_epr` must not import (they are extras, imported when an env is made)
OPTIONAL = ("rl_zoo3", "sb3_contrib", "optuna", "dm_control", "shimmy", "metaworld", "gymnasium_robotics", "ray", "minari")


def run_python(code: str, **extra_env: str) -> subprocess.CompletedProcess:
    env = {key: value for key, value in os.environ.items() if key != "MUJOCO_GL"}
    env.update(extra_env, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)


def test_import_leaves_environ_and_optional_packages_alone():
    # a fresh interpreter, so that the imports of the other tests do not count; gymnasium (a dependency) sets
    # PYGAME_HIDE_SUPPORT_PROMPT itself when it is imported, so the environment is read after importing it
    code = (
        "import json, os, sys\n"
        "import gymnasium\n"
        "before = dict(os.environ)\n"
        "import sb3_epr\n"
        "changed = {k: v for k, v in os.environ.items() if before.get(k) != v}\n"
        "removed = sorted(set(before) - set(os.environ))\n"
        f"loaded = sorted(m for m in {OPTIONAL!r} if m in sys.modules)\n"
        "print(json.dumps(dict(changed=changed, removed=removed, loaded=loaded, file=sb3_epr.__file__)))\n"
    )
    result = run_python(code)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.splitlines()[-1])
    assert report["file"].startswith(str(ROOT))
    assert report["changed"] == {} and report["removed"] == [], report
    assert report["loaded"] == [], report


def test_making_a_pixel_env_chooses_mujoco_gl_only_if_unset():
    from sb3_epr.wrappers.extras import choose_mujoco_gl

    saved = os.environ.get("MUJOCO_GL")
    try:
        os.environ["MUJOCO_GL"] = "osmesa"
        assert choose_mujoco_gl() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"
        del os.environ["MUJOCO_GL"]
        assert choose_mujoco_gl() == "egl" and os.environ["MUJOCO_GL"] == "egl"
    finally:
        if saved is None:
            os.environ.pop("MUJOCO_GL", None)
        else:
            os.environ["MUJOCO_GL"] = saved


@pytest.mark.parametrize("env_id", sorted(CLASSIC_VELOCITY_INDICES))
def test_classic_no_vel_ids_match_rl_zoo3(env_id):
    if env_id.startswith("LunarLander"):
        pytest.importorskip("Box2D")  # gymnasium[box2d] is not a dependency
    # this package's entry point itself (importing rl_zoo3 in this process re-registered the ids with rl-zoo3's)
    no_vel = make_classic_no_vel_env(env_id)
    # the same indices as rl-zoo3's MaskVelocityWrapper, and the same observations as rl-zoo3's wrapper gives
    assert {k: tuple(v) for k, v in rl_zoo3.wrappers.MaskVelocityWrapper.velocity_indices.items()} == {
        k: tuple(v) for k, v in CLASSIC_VELOCITY_INDICES.items()
    }
    reference = rl_zoo3.wrappers.MaskVelocityWrapper(gym.make(env_id))
    obs, _ = no_vel.reset(seed=3)
    expected, _ = reference.reset(seed=3)
    np.testing.assert_array_equal(obs, expected)
    np.testing.assert_array_equal(obs[list(CLASSIC_VELOCITY_INDICES[env_id])], 0)
    for _ in range(5):
        action = no_vel.action_space.sample()
        obs, *_ = no_vel.step(action)
        expected, *_ = reference.step(action)
        np.testing.assert_array_equal(obs, expected)
    name, version = env_id.split("-v")
    assert f"{name}NoVel-v{version}" in gym.registry


def test_pendulum_no_vel_works_without_rl_zoo3_installed():
    # rl-zoo3 made unimportable: the classic NoVel ids still make and step
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'rl_zoo3':\n"
        "            raise ModuleNotFoundError(name, name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import gymnasium as gym, sb3_epr\n"
        "env = gym.make('PendulumNoVel-v1'); obs, _ = env.reset(seed=0); env.step(env.action_space.sample())\n"
        "print(obs[2], 'rl_zoo3' in sys.modules)\n"
    )
    result = run_python(code)
    assert result.returncode == 0, result.stderr
    velocity, imported = result.stdout.split()
    assert float(velocity) == 0.0 and imported == "False", result.stdout


@pytest.mark.parametrize(
    ("env_id", "module", "extra"),
    [
        ("DMC-cheetah-run-v0", "shimmy", "dmc"),
        ("FetchReachPixels-v4", "gymnasium_robotics", "fetch"),
        ("MetaWorldReachPixels-v3", "metaworld", "metaworld"),
    ],
)
def test_env_of_a_missing_extra_names_the_extra(env_id, module, extra):
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.split('.')[0] == {module!r}:\n"
        "            raise ModuleNotFoundError(name, name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import gymnasium as gym, sb3_epr\n"
        f"gym.make({env_id!r})\n"
    )
    result = run_python(code)
    assert result.returncode != 0
    assert "ImportError" in result.stderr and f'pip install "sb3_epr[{extra}]"' in result.stderr, result.stderr[-2000:]


@pytest.mark.parametrize("name", ["epr_paper", "epr_paper.yml", "zoo_configs/epr_paper.yml", "epr_paper.yaml"])
def test_conf_file_short_names_resolve_to_the_shipped_config(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outside the checkout
    expected = zoo.CONFIG_DIR / "epr_paper.yml"
    if name.endswith(".yaml"):
        with pytest.raises(FileNotFoundError, match=r"no shipped config of that name.*epr_paper"):
            zoo.resolve_config(name)  # no such file
        return
    assert pathlib.Path(zoo.resolve_config(name)) == expected
    arguments = zoo._zoo_arguments("train", ["--env", "Pendulum-v1", "--conf-file", name])
    assert arguments[arguments.index("--conf-file") + 1] == str(expected)
    arguments = zoo._zoo_arguments("train", ["--env", "Pendulum-v1", f"--conf-file={name}"])
    assert f"--conf-file={expected}" in arguments


def test_conf_file_that_exists_is_kept_and_the_default_is_shipped(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "epr_paper.yml").write_text("Pendulum-v1:\n  n_timesteps: 10\n  policy: MlpPolicy\n")
    assert zoo.resolve_config("epr_paper.yml") == "epr_paper.yml"  # the user's own file wins
    assert zoo.resolve_config("benchmark/sac") == str(zoo.CONFIG_DIR / "benchmark" / "sac.yml")
    assert {"epr", "epr_paper", "benchmark/sac"} <= set(zoo.shipped_configs())
    arguments = zoo._zoo_arguments("train", ["--env", "Pendulum-v1"])
    assert arguments[arguments.index("--conf-file") + 1] == str(zoo.DEFAULT_CONFIG)
    assert zoo.DEFAULT_CONFIG.is_file()
    assert zoo.resolve_config("hyperparams.python.my_config") == "hyperparams.python.my_config"  # a module for rl-zoo3
    with pytest.raises(FileNotFoundError, match="epr_papr"):
        zoo.resolve_config("epr_papr")


def test_launcher_without_the_zoo_extra_names_it():
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'rl_zoo3':\n"
        "            raise ModuleNotFoundError(name, name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import sb3_epr.zoo\n"
    )
    result = run_python(code)
    assert result.returncode != 0
    assert 'pip install "sb3_epr[zoo]"' in result.stderr, result.stderr[-2000:]


def test_every_package_folder_has_an_init():
    # what a wheel built with packages=find: ships (ruff's INP001 checks the same)
    for folder in (ROOT / "sb3_epr").rglob("*"):
        if folder.is_dir() and folder.name != "__pycache__" and any(folder.glob("*.py")):
            assert (folder / "__init__.py").is_file(), folder
    assert (ROOT / "sb3_epr" / "py.typed").is_file()
