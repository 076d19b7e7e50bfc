"""The rl-zoo3 workflow after train, through the launcher: videos (real MP4 files), the Hugging Face Hub repository
(the real model card, a real local Hub cache read with HF_HUB_OFFLINE=1, then enjoy) and the plots."""

import json
import os
import pathlib
import pickle
import subprocess
import sys

import numpy as np
import pytest
import yaml

from sb3_epr import EPR, zoo
from sb3_epr.hub import PAPER_URL, describe_observation, download_from_hub
from sb3_epr.videos import read_frames

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = ["learning_starts:50", "batch_size:32", "policy_kwargs:dict(net_arch=dict(pi=[16],f=[16],g=[16],qf=[16]))"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def train(folder: pathlib.Path, env_id: str, steps: int, *extra: str, algo: str = "epr", params=TINY) -> pathlib.Path:
    """A tiny rl-zoo3 run through the launcher (in this process); :return: its run folder"""
    command = ["train", "--algo", algo, "--env", env_id, "-n", str(steps), "-f", str(folder), "--num-threads", "1"]
    zoo.main([*command, "--seed", "0", *extra, "-params", *params])
    (run,) = (folder / algo).glob(f"{env_id}_*")
    return run


def check_video(path: pathlib.Path, steps: int, size: tuple[int, int]) -> np.ndarray:
    """A real MP4 of a ``steps``-step recording: its frames (one per step, and the reset's) and their size."""
    assert path.is_file() and path.stat().st_size > 1000, path
    frames, fps = read_frames(path)
    # VecVideoRecorder captures the reset's frame and one per step; moviepy writes duration * fps of them
    assert steps <= len(frames) <= steps + 1, (len(frames), steps)
    assert frames.shape[1:] == (*size, 3) and fps > 0
    assert frames.std() > 0  # not a blank video
    return frames


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    """A 200-step EPR agent on Pendulum-v1, with checkpoints every 100 steps and evaluations."""
    folder = tmp_path_factory.mktemp("pendulum") / "logs"
    run = train(folder, "Pendulum-v1", 200, "--eval-freq", "100", "--eval-episodes", "1", "--save-freq", "100")
    return folder, run


def test_help_lists_the_commands_and_exits_0():
    result = subprocess.run([sys.executable, "-m", "sb3_epr.zoo", "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    for command in zoo.COMMANDS:
        assert f"  {command} " in result.stdout, command
    result = subprocess.run(
        [sys.executable, "-m", "sb3_epr.zoo", "record_video", "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0 and "--n-timesteps" in result.stdout, result.stderr


def test_record_video_of_a_200_step_pendulum_agent(pendulum_run, tmp_path):
    folder, _ = pendulum_run
    videos = tmp_path / "videos"
    zoo.main(["record_video", "--env", "Pendulum-v1", "-f", str(folder), "-n", "200", "-o", str(videos)])
    (video,) = videos.glob("*.mp4")
    assert video.name == "final-model-epr-Pendulum-v1-step-0-to-step-200.mp4"
    check_video(video, 200, (500, 500))


def test_record_video_of_a_masked_velocity_agent_passes_the_window(tmp_path, monkeypatch):
    run = train(tmp_path / "logs", "HopperNoVel-v5", 100)
    assert EPR.load(run / "HopperNoVel-v5.zip").history_length == 4  # zoo_configs/epr.yml's window
    states = []
    predict = EPR.predict

    def spy(self, observation, state=None, episode_start=None, deterministic=False):
        states.append(state)
        return predict(self, observation, state=state, episode_start=episode_start, deterministic=deterministic)

    monkeypatch.setattr(EPR, "predict", spy)
    videos = tmp_path / "videos"
    zoo.main(["record_video", "--env", "HopperNoVel-v5", "-f", str(tmp_path / "logs"), "-n", "60", "-o", str(videos)])
    (video,) = videos.glob("*.mp4")
    check_video(video, 60, (480, 480))
    # the window went back into predict at every step after the first, as enjoy passes it
    assert len(states) == 60 and states[0] is None and all(state is not None for state in states[1:])
    assert all(state.observations.shape[1] == 4 for state in states[1:])


def test_record_video_of_a_pixel_agent(tmp_path):
    size = ["--env-kwargs", "width:36", "height:36"]
    params = ["learning_starts:50", "batch_size:8", "buffer_size:500"]
    params += ["policy_kwargs:dict(net_arch=dict(pi=[16],f=[16],g=[16],qf=[16]))"]
    train(tmp_path / "logs", "FetchReachPixelsImage-v4", 60, *size, params=params)
    videos = tmp_path / "videos"
    arguments = ["--env", "FetchReachPixelsImage-v4", "-f", str(tmp_path / "logs"), "-n", "20", "-o", str(videos)]
    zoo.main(["record_video", *arguments])
    (video,) = videos.glob("*.mp4")
    assert video.name == "final-model-epr-FetchReachPixelsImage-v4-step-0-to-step-20.mp4"
    check_video(video, 20, (36, 36))  # the env's own frames, from the saved env_kwargs


def test_record_training_joins_checkpoints_final_and_best(pendulum_run, tmp_path):
    folder, _ = pendulum_run
    videos = tmp_path / "training"
    zoo.main(["record_training", "--env", "Pendulum-v1", "-f", str(folder), "-n", "20", "-o", str(videos), "--gif"])
    names = sorted(p.name for p in videos.glob("*.mp4"))
    assert names == [
        "best-model-epr-Pendulum-v1-step-0-to-step-20.mp4",
        "checkpoint-100-epr-Pendulum-v1-step-0-to-step-20.mp4",
        "checkpoint-200-epr-Pendulum-v1-step-0-to-step-20.mp4",
        "final-model-epr-Pendulum-v1-step-0-to-step-20.mp4",
        "training.mp4",
    ]
    parts = [read_frames(videos / name)[0] for name in names if name != "training.mp4"]
    joined, _ = read_frames(videos / "training.mp4")
    assert len(joined) == sum(len(part) for part in parts) and joined.shape[1:] == (500, 500, 3)
    # each part carries its label in a dark box at the top (the recorded Pendulum frames are white there)
    assert joined[:, 10:30, 240:260].mean() < 128 and parts[0][:, 10:30, 240:260].mean() > 200
    assert (videos / "training.gif").read_bytes()[:6] == b"GIF89a"
    with pytest.raises(FileNotFoundError, match="No run folder"):
        zoo.main(["record_training", "--env", "Pendulum-v1", "-f", str(tmp_path / "missing"), "--exp-id", "1"])


def test_describe_observation_names_the_mask():
    assert describe_observation("Pendulum-v1").startswith("none: the agent sees the whole observation")
    text = describe_observation("HopperNoVel-v5")
    assert "`MujocoMaskVelocityWrapper` zeroes the entries [5, 6, 7, 8, 9, 10] (qvel, cvel)" in text, text
    assert "of the 11-dimensional observation" in text


def test_push_to_hub_builds_the_repository_then_load_from_the_local_cache_and_enjoy(tmp_path, monkeypatch):
    import huggingface_hub

    logs = tmp_path / "logs"
    run = train(logs, "PendulumNoVel-v1", 200, "--eval-freq", "100", "--eval-episodes", "1", params=[*TINY, "normalize:True"])
    uploads = []

    def create_repo(self, repo_id, **kwargs):
        uploads.append(("create_repo", repo_id))
        return f"https://huggingface.co/{repo_id}"

    def upload_folder(self, repo_id, folder_path, commit_message=None, **kwargs):
        uploads.append(("upload_folder", repo_id, pathlib.Path(folder_path).resolve(), commit_message))

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", create_repo)
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    monkeypatch.chdir(tmp_path)
    cache = tmp_path / "hf_cache"
    arguments = ["--env", "PendulumNoVel-v1", "-f", str(logs), "-orga", "someone", "-n", "100", "--n-eval-episodes", "2"]
    zoo.main(["push_to_hub", *arguments, "--local-cache", str(cache), "-m", "EPR on PendulumNoVel-v1"])

    repo = tmp_path / "hub" / "epr-PendulumNoVel-v1"
    # everything up to the upload call, and the upload call itself with that folder
    assert uploads == [
        ("create_repo", "someone/epr-PendulumNoVel-v1"),
        ("upload_folder", "someone/epr-PendulumNoVel-v1", repo, "EPR on PendulumNoVel-v1"),
    ]
    expected = {".gitattributes", "README.md", "args.yml", "config.yml", "env_kwargs.yml", "epr-PendulumNoVel-v1.zip"}
    expected |= {"results.json", "replay.mp4", "train_eval_metrics.zip", "vec_normalize.pkl"}
    assert expected <= {p.name for p in repo.iterdir()}
    assert (repo / "config.yml").read_text() == (run / "PendulumNoVel-v1" / "config.yml").read_text()
    assert "*.mp4 filter=lfs" in (repo / ".gitattributes").read_text()
    # the trained zip as it is (not the buffer-free model loaded to evaluate it)
    assert (repo / "epr-PendulumNoVel-v1.zip").read_bytes() == (run / "PendulumNoVel-v1.zip").read_bytes()
    model = EPR.load(repo / "epr-PendulumNoVel-v1.zip")
    assert model.history_length == 4 and model.num_timesteps == 200 and model.buffer_size == 100_000
    check_video(repo / "replay.mp4", 100, (500, 500))

    # the model card: EPR, the paper, the window, the mask, the evaluation, the hyper-parameters
    card = (repo / "README.md").read_text()
    results = json.loads((repo / "results.json").read_text())
    assert results["n_eval_episodes"] == 2 and results["is_deterministic"] and results["num_timesteps"] == 200
    header, body = card.split("---\n")[1:3]
    metadata = yaml.safe_load(header)
    assert metadata["model-index"][0]["name"] == "EPR" and "PendulumNoVel-v1" in metadata["tags"]
    value = metadata["model-index"][0]["results"][0]["metrics"][0]["value"]
    assert value == f"{results['mean_reward']:.2f} +/- {results['std_reward']:.2f}"
    assert "# **EPR** Agent playing **PendulumNoVel-v1**" in body and PAPER_URL in body
    assert "History window: L = 4" in body
    assert "`MaskVelocityWrapper` zeroes the entries [2] of the 3-dimensional observation" in body
    assert f"Mean return **{value}**" in body and "over 2 episodes, deterministic" in body
    assert "'history_length': 4" in body and "'norm_obs': True" in body
    assert "python -m sb3_epr.zoo load_from_hub --algo epr --env PendulumNoVel-v1 -orga someone" in body
    assert "EnjoyEPR" not in card

    # --no-upload builds the folder again and calls nothing of the Hub
    uploads.clear()
    zoo.main(["push_to_hub", *arguments, "--no-upload", "--no-render"])
    assert uploads == [] and not (repo / "replay.mp4").exists()

    # load_from_hub from the local cache only (HF_HUB_OFFLINE=1), then enjoy the downloaded agent
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(cache), "TRUST_REMOTE_CODE": "True"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    env["OMP_NUM_THREADS"] = "1"
    downloaded = tmp_path / "downloaded"
    command = [sys.executable, "-m", "sb3_epr.zoo", "load_from_hub", "--env", "PendulumNoVel-v1", "-orga", "someone"]
    result = subprocess.run([*command, "-f", str(downloaded)], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    run_dir = downloaded / "epr" / "PendulumNoVel-v1_1"
    assert {p.name for p in (run_dir / "PendulumNoVel-v1").iterdir()} == {
        "args.yml",
        "config.yml",
        "env_kwargs.yml",
        "vecnormalize.pkl",
    }
    assert (run_dir / "evaluations.npz").is_file() and (run_dir / "PendulumNoVel-v1.zip").is_file()
    enjoy = [sys.executable, "-m", "sb3_epr.zoo", "enjoy", "--env", "PendulumNoVel-v1", "-f", str(downloaded)]
    result = subprocess.run([*enjoy, "-n", "201", "--no-render"], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Episode Length 200" in result.stdout and "1 Episodes" in result.stdout

    # the download refuses to unpickle without TRUST_REMOTE_CODE=True
    with pytest.raises(ValueError, match="TRUST_REMOTE_CODE"):
        monkeypatch.delenv("TRUST_REMOTE_CODE", raising=False)
        download_from_hub("epr", "PendulumNoVel-v1", 1, downloaded, "someone")


def test_push_to_hub_refuses_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="--algo ppo2: unknown algorithm"):
        zoo.main(["push_to_hub", "--algo", "ppo2", "--env", "Pendulum-v1", "-f", str(tmp_path), "-orga", "x"])
    with pytest.raises(ValueError, match="--n-eval-episodes must be at least 1"):
        zoo.main(["push_to_hub", "--env", "Pendulum-v1", "-f", str(tmp_path), "-orga", "x", "--n-eval-episodes", "0"])


def test_plots_of_epr_beside_sac_from_one_log_folder(tmp_path, capsys):
    import matplotlib.pyplot as plt

    logs = tmp_path / "logs"
    evaluations = ["--eval-freq", "200", "--eval-episodes", "2"]
    train(logs, "Pendulum-v1", 400, *evaluations)
    train(logs, "Pendulum-v1", 400, *evaluations, algo="sac", params=["learning_starts:50", "batch_size:32"])
    figure = tmp_path / "plots" / "train.png"
    arguments = ["plot_train", "--algo", "epr", "sac", "--env", "Pendulum-v1", "-f", str(logs), "-w", "1"]
    zoo.main([*arguments, "--save-figure", str(figure)])
    assert figure.read_bytes()[:8] == PNG_MAGIC and figure.stat().st_size > 5000
    labels = [line.get_label() for line in plt.gcf().gca().get_lines()]
    assert labels == ["EPR Pendulum-v1_1", "SAC Pendulum-v1_1"]
    plt.close("all")

    figure = tmp_path / "plots" / "evals.png"
    capsys.readouterr()
    arguments = ["all_plots", "--algos", "epr", "sac", "--env", "Pendulum-v1", "-f", str(logs), "--no-million"]
    zoo.main([*arguments, "--save-figure", str(figure), "-o", str(tmp_path / "plots" / "evals")])
    assert figure.read_bytes()[:8] == PNG_MAGIC and figure.stat().st_size > 5000
    table = capsys.readouterr().out
    assert "|Environments|" in table and "EPR" in table and "SAC" in table
    with open(tmp_path / "plots" / "evals.pkl", "rb") as file:
        results = pickle.load(file)
    for algo in ("EPR", "SAC"):
        curve = results["Pendulum-v1"][f"{algo}-{logs}"]
        assert list(curve["timesteps"]) == [200, 400] and np.all(np.isfinite(curve["mean"]))
    plt.close("all")

    with pytest.raises(ValueError, match="no curve for epr"):
        zoo.main(["plot_train", "--env", "Pendulum-v1", "-f", str(logs), "--save-figure", str(figure)])  # -w 100
    with pytest.raises(ValueError, match="with a suffix"):
        zoo.main(["plot_train", "--env", "Pendulum-v1", "-f", str(logs), "--save-figure", str(tmp_path / "plot")])
    plt.close("all")
