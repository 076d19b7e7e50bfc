"""
Videos of trained agents: ``python -m sb3_epr.zoo record_training`` and the MP4 helpers of the launcher.

``record_training`` takes the arguments of rl-zoo3's ``record_training`` script and does what it does: one video of
each checkpoint (``rl_model_<steps>_steps.zip``), of the final model and of the best model of a run, each recorded by
rl-zoo3's ``record_video`` with EPR registered (so the history window is passed along as in ``enjoy``), labelled
("checkpoint 1000", "final model", "best model") and joined into ``<videos>/training.mp4`` (``--gif`` also writes
``training.gif``). Unlike rl-zoo3's script it needs no ``ffmpeg`` on the ``PATH`` (imageio's own binary reads and
writes the files) and no ``python`` on the ``PATH``. Needs the zoo extra (``pip install "sb3_epr[zoo]"``).
"""

import argparse
import os
import pathlib
import re
import shutil
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_epr import zoo_scripts

# rl-zoo3's CheckpointCallback names: rl_model_<steps>_steps.zip
CHECKPOINT = re.compile(r"^rl_model_(\d+)_steps\.zip$")
GIF_FPS = 10


def read_frames(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """
    Read every frame of a video file.

    :param path: an MP4 (or any format ffmpeg reads)
    :return: the frames, ``(n_frames, height, width, 3)`` uint8, and the frame rate
    """
    import imageio.v2 as imageio

    reader: Any
    with imageio.get_reader(os.fspath(path)) as reader:
        fps = float(reader.get_meta_data().get("fps", 30.0))
        frames = np.stack([np.asarray(frame)[..., :3] for frame in reader])
    return frames, fps


def label_frames(frames: np.ndarray, text: str) -> np.ndarray:
    """
    Write ``text`` at the top of each frame, white on a dark box (as rl-zoo3's ``record_training`` does with ffmpeg).

    :param frames: ``(n_frames, height, width, 3)`` uint8
    :param text: the label
    :return: the labelled frames (a copy)
    """
    from PIL import Image, ImageDraw, ImageFont

    height = frames.shape[1]
    font = ImageFont.load_default(size=max(10, height // 20))
    labelled = np.empty_like(frames)
    for index, frame in enumerate(frames):
        image = Image.fromarray(frame)
        draw = ImageDraw.Draw(image)
        left, top, right, bottom = draw.textbbox((0, 0), text, font=font)
        x = (frame.shape[1] - (right - left)) // 2
        y = max(4, height // 40)
        draw.rectangle((x - 5, y - 5 + top, x + right - left + 5, y + bottom + 5), fill=(0, 0, 0))
        draw.text((x, y), text, fill=(255, 255, 255), font=font)
        labelled[index] = np.asarray(image)
    return labelled


def join_videos(videos: Sequence[tuple[str | os.PathLike, str]], output: str | os.PathLike, gif: bool = False) -> None:
    """
    Join labelled videos into one MP4 (H.264), in the given order.

    :param videos: ``(path, label)`` pairs; every video must have the frame size of the first one
    :param output: the MP4 to write
    :param gif: also write the same frames at :data:`GIF_FPS` frames per second next to it, as ``.gif``
    :raises ValueError: when there is no video, or the frame sizes differ
    """
    import imageio.v2 as imageio

    if not videos:
        raise ValueError("join_videos: no video to join")
    parts: list[np.ndarray] = []
    fps = 30.0
    for index, (path, label) in enumerate(videos):
        frames, rate = read_frames(path)
        if index == 0:
            fps = rate
        elif frames.shape[1:] != parts[0].shape[1:]:
            raise ValueError(f"{path}: frames of {frames.shape[1:]}, expected {parts[0].shape[1:]} as in {videos[0][0]}")
        parts.append(label_frames(frames, label) if label else frames)
    joined = np.concatenate(parts)
    imageio.mimwrite(os.fspath(output), list(joined), fps=fps, codec="libx264", macro_block_size=2)
    if gif:
        step = max(1, round(fps / GIF_FPS))
        gif_path = pathlib.Path(output).with_suffix(".gif")
        imageio.mimwrite(os.fspath(gif_path), list(joined[::step]), duration=1000 * step / fps, loop=0)


def _label(name: str) -> str:
    """rl-zoo3's label: the first two words of the video's name (``checkpoint-1000-...`` -> ``checkpoint 1000``)."""
    match = re.match(r"^(\w+)-(\w+)", name)
    return f"{match.group(1)} {match.group(2)}" if match else ""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        "sb3_epr.zoo record_training",
        description="Record a video of every checkpoint, the final and the best model of a run, and join them.",
    )
    parser.add_argument("--env", help="environment ID", type=str, default="CartPole-v1")
    parser.add_argument("-f", "--folder", help="Log folder", type=str, default="rl-trained-agents")
    parser.add_argument("-o", "--output-folder", help="Output folder (default: <run>/videos)", type=str)
    parser.add_argument("--algo", help="RL Algorithm", default=zoo_scripts.ALGO_NAME, type=str)
    parser.add_argument("-n", "--n-timesteps", help="number of timesteps of each video", default=1000, type=int)
    parser.add_argument("--n-envs", help="number of environments", default=1, type=int)
    parser.add_argument("--deterministic", action="store_true", default=False, help="Use deterministic actions")
    parser.add_argument("-g", "--gif", action="store_true", default=False, help="Also write the video as a GIF")
    parser.add_argument("--seed", help="Random generator seed", type=int, default=0)
    parser.add_argument("--exp-id", help="Experiment ID (default: 0: latest, -1: no exp folder)", default=0, type=int)
    return parser


def record_training(argv: Sequence[str]) -> pathlib.Path:
    """
    ``python -m sb3_epr.zoo record_training``: rl-zoo3's ``record_training`` with EPR registered.

    :param argv: rl-zoo3's ``record_training`` arguments
    :return: the path of ``training.mp4``
    :raises FileNotFoundError: when the run folder or every model in it is missing
    """
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import get_latest_run_id

    args = _parser().parse_args(argv)
    if args.n_timesteps < 1:
        raise ValueError(f"--n-timesteps must be at least 1, got {args.n_timesteps}")
    env_name = EnvironmentName(args.env)
    exp_id = args.exp_id
    if exp_id == 0:
        exp_id = get_latest_run_id(os.path.join(args.folder, args.algo), env_name)
        print(f"Loading latest experiment, id={exp_id}")
    log_path = pathlib.Path(args.folder, args.algo, f"{env_name}_{exp_id}" if exp_id > 0 else "")
    if not log_path.is_dir():
        raise FileNotFoundError(f"No run folder {log_path} (train one with `python -m sb3_epr.zoo train`, or check -f)")
    video_folder = pathlib.Path(args.output_folder or log_path / "videos").resolve()
    shutil.rmtree(video_folder, ignore_errors=True)
    video_folder.mkdir(parents=True)

    checkpoints = sorted(int(m.group(1)) for p in log_path.iterdir() if (m := CHECKPOINT.match(p.name)) and p.is_file())
    common = ["--env", args.env, "--algo", args.algo, "--exp-id", str(exp_id), "-f", args.folder]
    common += ["-o", str(video_folder), "-n", str(args.n_timesteps), "--n-envs", str(args.n_envs)]
    common += ["--seed", str(args.seed), "--no-render"] + (["--deterministic"] if args.deterministic else [])
    runs = [["--load-checkpoint", str(steps)] for steps in checkpoints]
    if (log_path / f"{env_name}.zip").is_file():
        runs.append([])
    if (log_path / "best_model.zip").is_file():
        runs.append(["--load-best"])
    if not runs:
        raise FileNotFoundError(f"No model in {log_path}: expected {env_name}.zip, best_model.zip or rl_model_*_steps.zip")
    for extra in runs:
        zoo_scripts.run_zoo_module("rl_zoo3.record_video", "record_video", [*common, *extra])

    def order(path: pathlib.Path) -> tuple[int, int]:
        kind = path.name.split("-")[0]
        steps = re.match(r"^checkpoint-(\d+)-", path.name)
        return {"checkpoint": 0, "final": 1, "best": 2}.get(kind, 3), int(steps.group(1)) if steps else 0

    recorded = sorted(video_folder.glob("*.mp4"), key=order)
    output = video_folder / "training.mp4"
    join_videos([(path, _label(path.name)) for path in recorded], output, gif=args.gif)
    print(f"Saving video to {output}")
    return output
