"""rl-zoo3 launcher (python -m sb3_epr.zoo), zoo_configs/ and the Optuna search: real rl-zoo3 runs and storages."""

import inspect
import os
import pathlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import optuna
import pytest
import rl_zoo3
import yaml
from rl_zoo3 import hyperparams_opt

from sb3_epr import EPR, register_envs, zoo
from sb3_epr.hyperparams import NET_ARCHS, convert_epr_params, sample_epr_params

ROOT = pathlib.Path(__file__).resolve().parent.parent
CPU_CONFIG = ROOT / "zoo_configs" / "epr.yml"
PAPER_CONFIG = ROOT / "zoo_configs" / "epr_paper.yml"
# keys that rl-zoo3's ExperimentManager consumes itself (the rest go to the algorithm's constructor)
ZOO_KEYS = {"n_timesteps", "policy", "normalize", "env_wrapper", "vec_env_wrapper", "callback", "n_envs", "frame_stack"}
ZOO_KEYS |= {"env_kwargs", "monitor_kwargs", "noise_type", "noise_std", "policy_kwargs"}
TINY = ["learning_starts:50", "batch_size:32", "policy_kwargs:dict(net_arch=dict(pi=[16],f=[16],g=[16],qf=[16]))"]
# continuous-action classic NoVel ids registered by rl-zoo3 (the discrete ones are not for EPR)
CLASSIC_IDS = ["Pendulum-v1", "PendulumNoVel-v1", "MountainCarContinuousNoVel-v0", "LunarLanderContinuousNoVel-v3"]


def zoo_command(*arguments: str) -> list[str]:
    return [sys.executable, "-m", "sb3_epr.zoo", *arguments, "--num-threads", "1"]


def run(command: list[str], cwd: pathlib.Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.mark.parametrize("path", [CPU_CONFIG, PAPER_CONFIG], ids=["cpu", "paper"])
def test_configs_cover_every_env_and_build(path):
    config = yaml.safe_load(path.read_text())
    expected = set(register_envs()) | set(CLASSIC_IDS)
    assert expected - set(config) == set(), f"missing entries in {path.name}"
    constructor = set(inspect.signature(EPR.__init__).parameters) - {"self", "policy", "env"}
    for env_id, entry in config.items():
        assert env_id in gym.registry, env_id
        assert isinstance(entry["n_timesteps"], int | float) and entry["n_timesteps"] > 0, env_id
        assert set(entry) - ZOO_KEYS <= constructor, (env_id, set(entry) - ZOO_KEYS - constructor)
        pomdp = "NoVel" in env_id or "-pomdp" in env_id
        assert entry.get("history_length", 1) == (4 if pomdp else 1), env_id
        bonus = entry.get("bonus_coef", 0.0) != 0.0
        if path == CPU_CONFIG:  # EPR's defaults, "three heads, two steps", without the bonus; the paper's with it
            assert entry.get("critic_encoder_grad_scale") == (None if bonus else 1.0), env_id
            assert "encoder_per_head" not in entry.get("policy_kwargs", ""), env_id  # the policy default applies
            assert entry["gradient_steps"] == (1 if bonus else 2), env_id
            assert entry.get("train_freq", 1) == 1, env_id  # so that gradient_steps is the updates per env step
        else:  # the paper's settings: one update per env step, as SAC
            assert entry["gradient_steps"] == 1, env_id
        expected_policy = "CnnPolicy" if env_id.endswith("Image-v4") or env_id.endswith("Image-v3") else None
        if "Pixels" in env_id:
            assert entry["policy"] == (expected_policy or "MultiInputPolicy"), env_id
        else:
            assert entry["policy"] == "MlpPolicy", env_id
    # every distinct MlpPolicy setting builds an EPR (on Pendulum: the widths do not depend on the env)
    seen = set()
    for entry in config.values():
        kwargs = {k: v for k, v in entry.items() if k not in ZOO_KEYS}
        key = repr(sorted(kwargs.items())) + entry.get("policy_kwargs", "")
        if entry["policy"] != "MlpPolicy" or key in seen:
            continue
        seen.add(key)
        kwargs["buffer_size"] = 100
        policy_kwargs = eval(entry["policy_kwargs"]) if "policy_kwargs" in entry else None
        model = EPR("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, **kwargs)
        if policy_kwargs is not None:
            for name, widths in policy_kwargs["net_arch"].items():
                assert model.policy.net_arch[name] == widths


def test_paper_config_is_table_5():
    config = yaml.safe_load(PAPER_CONFIG.read_text())
    for env_id in ("HalfCheetah-v5", "HopperNoVel-v5", "DMC-cheetah-run-v0", "DMC-walker-run-sparse-v0"):
        entry = config[env_id]
        assert entry["learning_rate"] == 3e-4 and entry["model_learning_rate"] == 3e-4
        assert entry["gamma"] == 0.99 and entry["tau"] == 0.005 and entry["model_tau"] == 0.005
        assert entry["batch_size"] == 256
        net_arch = eval(entry["policy_kwargs"])["net_arch"]
        assert net_arch["f"] == net_arch["g"] == [1024, 1024, 1024] and net_arch["qf"] == [1024]
        assert net_arch["pi"] == ([1024, 1024] if env_id.startswith("DMC") else [256, 256])
        assert entry.get("bonus_coef", 0.0) == (5.0 if env_id.startswith("DMC") else 0.0)
        # the paper's critic: the full TD gradient into one f shared by the heads (EPR's default f per head is
        # left out by the bonus, or turned off)
        assert entry["critic_encoder_grad_scale"] == 1.0
        per_head_default = entry.get("bonus_coef", 0.0) == 0.0
        assert eval(entry["policy_kwargs"]).get("encoder_per_head", per_head_default) is False, env_id


def test_register_and_sampler():
    zoo.register_epr()
    assert rl_zoo3.ALGOS["epr"] is EPR
    assert hyperparams_opt.HYPERPARAMS_SAMPLER["epr"] is sample_epr_params
    zoo.register_epr(enjoy=True)
    assert issubclass(rl_zoo3.ALGOS["epr"], EPR)
    zoo.register_epr()
    study = optuna.create_study()
    trial = study.ask()
    params = sample_epr_params(trial, 1, 1, {"using_her_replay_buffer": False})
    assert params == convert_epr_params(trial.params)
    assert params["policy_kwargs"]["net_arch"] == NET_ARCHS[trial.params["net_arch"]]
    assert 32 <= params["batch_size"] <= 512 and 0.97 <= params["gamma"] < 1.0
    assert set(params) - {"policy_kwargs"} <= set(inspect.signature(EPR.__init__).parameters)
    with pytest.raises(ValueError, match="net_arch"):
        convert_epr_params({**trial.params, "net_arch": "huge"})


def load_saved_config(path: pathlib.Path) -> dict:
    """rl-zoo3's saved config.yml (an OrderedDict dumped with Python tags)."""
    return dict(yaml.load(path.read_text(), Loader=yaml.UnsafeLoader))


def test_train_then_enjoy(tmp_path, capsys, monkeypatch):
    arguments = ["--env", "PendulumNoVel-v1", "-n", "200", "-f", "logs", "--eval-freq", "100", "--eval-episodes", "1"]
    run(zoo_command("train", "--algo", "epr", *arguments, "-params", *TINY), tmp_path)
    run_dir = tmp_path / "logs" / "epr" / "PendulumNoVel-v1_1"
    assert (run_dir / "PendulumNoVel-v1.zip").is_file()
    evaluations = np.load(run_dir / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [100, 200]
    saved = load_saved_config(run_dir / "PendulumNoVel-v1" / "config.yml")
    assert saved["history_length"] == 4  # from zoo_configs/epr.yml, the launcher's default config
    model = EPR.load(run_dir / "PendulumNoVel-v1.zip")
    assert model.history_length == 4 and model.policy.net_arch["f"] == [16]

    # enjoy (in this process, through the launcher): loads it and plays one 200-step episode
    monkeypatch.chdir(tmp_path)
    zoo.main(["enjoy", "--algo", "epr", "--env", "PendulumNoVel-v1", "-f", "logs", "-n", "201", "--no-render"])
    out = capsys.readouterr().out
    assert "Episode Length 200" in out and "1 Episodes" in out
    assert rl_zoo3.ALGOS["epr"] is not EPR  # enjoy registered the buffer-free loader


def test_optimize_journal_storage_and_load_trial(tmp_path, monkeypatch):
    journal = tmp_path / "optuna" / "epr.log"
    common = ["--algo", "epr", "--env", "Pendulum-v1", "-n", "150", "-f", "logs", "--eval-episodes", "1"]
    run(
        zoo_command(
            "optimize",
            *common,
            "--n-trials",
            "2",
            "--n-evaluations",
            "1",
            "--storage",
            str(journal),
            "--study-name",
            "epr-pendulum",
            "--no-optim-plots",
            "-params",
            "learning_starts:50",
        ),
        tmp_path,
    )
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(journal)))
    study = optuna.load_study(study_name="epr-pendulum", storage=storage)
    finished = [t for t in study.trials if t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)]
    assert len(finished) == 2
    assert list((tmp_path / "logs" / "epr").glob("report_Pendulum-v1_2-trials-150-*.csv"))

    # train (in this process) with trial 1's hyper-parameters, read back from the storage through the EPR converter
    monkeypatch.chdir(tmp_path)
    zoo.main(
        ["train", *common, "--storage", str(journal), "--study-name", "epr-pendulum", "--trial-id", "1", "--num-threads", "1"]
    )
    (config_path,) = (tmp_path / "logs" / "epr").glob("Pendulum-v1_*/Pendulum-v1/config.yml")  # the training run
    config = load_saved_config(config_path)
    assert config["learning_rate"] == study.trials[1].params["learning_rate"]
    assert config["batch_size"] == 2 ** study.trials[1].params["batch_size_pow"]
    assert config["policy_kwargs"]["net_arch"] == NET_ARCHS[study.trials[1].params["net_arch"]]


@pytest.mark.slow
def test_two_workers_share_one_rdb_study(tmp_path):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    command = zoo_command(
        "optimize", "--algo", "epr", "--env", "Pendulum-v1", "-n", "120", "-f", "logs", "--eval-episodes", "1",
        "--n-trials", "1", "--n-evaluations", "1", "--storage", url, "--study-name", "shared", "--no-optim-plots",
        "-params", "learning_starts:40",
    )  # fmt: skip
    # create the study (and the schema) once, as one would before starting workers on several machines
    optuna.create_study(storage=url, study_name="shared", direction="maximize")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    workers = []
    for index in range(2):
        workdir = tmp_path / f"worker{index}"
        workdir.mkdir()
        workers.append(subprocess.Popen(command, cwd=workdir, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    outputs = [worker.communicate(timeout=300)[0].decode() for worker in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-3000:]
    study = optuna.load_study(study_name="shared", storage=url)
    assert len(study.trials) == 2
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
    # each worker reported its own trial, and saw the other's when it finished (2 trials in the study)
    assert {t.number for t in study.trials} == {0, 1}
    assert sum("Number of finished trials:  2" in output for output in outputs) >= 1


def test_bad_command():
    with pytest.raises(SystemExit, match="usage"):
        zoo.main(["fit", "--algo", "epr"])


def test_exploration_arms_differ_only_in_beta():
    """benchmarks.compare's "exploration" grid: EPR and "EPR (no bonus)" (bonus_coef 0) build the same critic."""
    entry = yaml.safe_load((ROOT / "zoo_configs" / "benchmark" / "epr_exploration.yml").read_text())["DMC-pendulum-swingup-v0"]
    kwargs = {k: v for k, v in entry.items() if k not in ZOO_KEYS} | {"buffer_size": 100}
    policy_kwargs = eval(entry["policy_kwargs"])
    models = [
        EPR("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, **{**kwargs, "bonus_coef": beta}) for beta in (5.0, 0.0)
    ]
    assert [m.critic_encoder_grad_scale for m in models] == [1.0, 1.0]
    assert [m.policy.encoder_per_head for m in models] == [False, False]
    shapes = [[tuple(v.shape) for v in m.policy.state_dict().values()] for m in models]
    assert shapes[0] == shapes[1]
