"""
The Hugging Face Hub: ``python -m sb3_epr.zoo push_to_hub`` and ``load_from_hub``.

``push_to_hub`` takes the arguments of rl-zoo3's ``push_to_hub`` script and builds the same repository folder
(``hub/<repo name>/`` by default): the model zip (and its unzipped content), rl-zoo3's ``config.yml``, ``args.yml``
and ``env_kwargs.yml``, ``vec_normalize.pkl`` when the run used VecNormalize, the training and evaluation logs
(``train_eval_metrics.zip``), the evaluation (``results.json``), a replay video (``replay.mp4``) and a model card
(``README.md``) that names the algorithm EPR, links the paper, and gives the hyper-parameters, the env's observation
mask, the history window and the evaluation result. Then it uploads the folder with ``huggingface_hub``
(``HfApi.create_repo`` and ``HfApi.upload_folder``). ``--no-upload`` stops before the upload; ``--local-cache``
also stores the folder in the local Hugging Face cache as a download would, so that ``load_from_hub`` with
``HF_HUB_OFFLINE=1`` finds it with no network.

``load_from_hub`` takes rl-zoo3's ``load_from_hub`` arguments and writes the downloaded agent into rl-zoo3's log
layout (``<folder>/<algo>/<env>_<id>/``), where ``enjoy``, ``record_video`` and ``push_to_hub`` find it. A zip is a
pickle: as in rl-zoo3, the download runs only with ``TRUST_REMOTE_CODE=True`` in the environment.

Needs the zoo extra (``pip install "sb3_epr[zoo]"``).
"""

import argparse
import datetime
import hashlib
import json
import os
import pathlib
import shutil
import tempfile
import zipfile
from collections.abc import Sequence
from copy import deepcopy
from pprint import pformat
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecVideoRecorder, unwrap_vec_normalize

from sb3_epr import EPR, __version__, zoo_scripts

PAPER_TITLE = "Energy-based Predictive Representations for Partially Observed Reinforcement Learning"
PAPER_URL = "https://proceedings.mlr.press/v216/zhang23b.html"
PAPER_CITATION = "Zhang, Ren, Xiao, Xiao, Gonzalez, Schuurmans and Dai, UAI 2023"
# the repository files that rl-zoo3's load_from_hub reads (vec_normalize.pkl only when there is one)
REPOSITORY_FILES = ("config.yml", "args.yml", "env_kwargs.yml", "train_eval_metrics.zip")
# rl-zoo3 names EPR's zoo entry "epr": the Hub's model names are <algo>-<env>
ALGORITHM_NAMES = {zoo_scripts.ALGO_NAME: "EPR"}
# rl-zoo3's off-policy algorithms, loaded with a 1-transition replay buffer
OFF_POLICY_ALGOS = ("qrdqn", "dqn", "ddpg", "sac", "her", "td3", "tqc", "crossq")


def observation_mask(env: gym.Env) -> dict[str, Any] | None:
    """
    The observation mask of an env, as its masking wrapper applies it (velocity masks of the ``NoVel`` ids, the
    ``-pomdp`` DM Control ids, rl-zoo3's ``MaskVelocityWrapper``): the first wrapper of the chain with a 0/1 ``mask``.

    :param env: the env (wrapped)
    :return: ``dict(wrapper=name, masked=[indices], size=observation size, terms=[segment names] or None)``, or
        None when no wrapper masks the observation
    """
    layer: Any = env
    while layer is not None:
        mask = getattr(layer, "__dict__", {}).get("mask")
        if isinstance(mask, np.ndarray) and isinstance(layer, gym.ObservationWrapper):
            terms = getattr(layer, "mask_terms", None)
            return dict(
                wrapper=type(layer).__name__,
                masked=[int(i) for i in np.flatnonzero(mask.reshape(-1) == 0)],
                size=int(mask.size),
                terms=list(terms) if terms is not None else None,
            )
        layer = getattr(layer, "env", None)
    return None


def describe_observation(env_id: str, env_kwargs: dict[str, Any] | None = None) -> str:
    """
    One sentence on what the agent observes of ``env_id``: which entries its mask zeroes, or that nothing is masked.

    :param env_id: a registered env id
    :param env_kwargs: the env's keyword arguments (``render_mode`` is ignored)
    :return: Markdown text
    """
    kwargs = {key: value for key, value in (env_kwargs or {}).items() if key != "render_mode"}
    env = gym.make(env_id, **kwargs)
    try:
        mask = observation_mask(env)
        space = env.observation_space
    finally:
        env.close()
    if mask is None:
        shape = getattr(space, "shape", None)
        return f"none: the agent sees the whole observation ({type(space).__name__} of shape {shape})."
    terms = f" ({', '.join(mask['terms'])})" if mask["terms"] else ""
    return (
        f"`{mask['wrapper']}` zeroes the entries {mask['masked']}{terms} of the {mask['size']}-dimensional "
        "observation (a POMDP: the agent never sees them)."
    )


def history_window(model: BaseAlgorithm) -> int:
    """:return: the history window L of an EPR model (1 for a model without one: it acts on the last observation)"""
    return int(getattr(model, "history_length", 1))


def generate_model_card(
    algo: str,
    model: BaseAlgorithm,
    organization: str,
    repo_name: str,
    env_id: str,
    evaluation: dict[str, Any],
    hyperparams: dict[str, Any],
    env_kwargs: dict[str, Any],
) -> tuple[str, dict[str, Any]]:
    """
    The model card (``README.md``) and its metadata.

    :param algo: the rl-zoo3 name (``epr``)
    :param model: the trained model
    :param organization: the Hub user or organization
    :param repo_name: the repository's name
    :param env_id: the env id
    :param evaluation: what :func:`evaluate` returned
    :param hyperparams: the run's hyper-parameters (rl-zoo3's ``config.yml``)
    :param env_kwargs: the env's keyword arguments
    :return: the card's Markdown body and its metadata (tags and the model-index evaluation result)
    """
    from huggingface_hub.repocard import metadata_eval_result

    name = ALGORITHM_NAMES.get(algo, type(model).__name__)
    is_epr = isinstance(model, EPR)
    mean, std = evaluation["mean_reward"], evaluation["std_reward"]
    tags = [env_id, "deep-reinforcement-learning", "reinforcement-learning", "stable-baselines3"]
    metadata: dict[str, Any] = dict(library_name="stable-baselines3", tags=tags + (["sb3_epr", "EPR"] if is_epr else []))
    metadata.update(
        metadata_eval_result(
            model_pretty_name=name,
            task_pretty_name="reinforcement-learning",
            task_id="reinforcement-learning",
            metrics_pretty_name="mean_reward",
            metrics_id="mean_reward",
            metrics_value=f"{mean:.2f} +/- {std:.2f}",
            dataset_pretty_name=env_id,
            dataset_id=env_id,
        )
    )
    window = history_window(model)
    observation = describe_observation(env_id, env_kwargs)
    acting = "the last observation only" if window == 1 else f"the last {window} observations and the actions between them"
    algorithm = (
        f"**EPR** (Energy-based Predictive Representations, [{PAPER_TITLE}]({PAPER_URL}), {PAPER_CITATION})"
        if is_epr
        else f"**{name}**"
    )
    repo_id = f"{organization}/{repo_name}"
    deterministic = "deterministic" if evaluation["is_deterministic"] else "stochastic"
    card = f"""
# **{name}** Agent playing **{env_id}**

This is a trained model of an {algorithm} agent playing **{env_id}**, trained with sb3_epr {__version__} (EPR for
[Stable-Baselines3](https://github.com/DLR-RM/stable-baselines3)) and the [RL Zoo](https://github.com/DLR-RM/rl-baselines3-zoo).

## Observation and history window

- Observation mask: {observation}
- History window: L = {window}. The agent acts on {acting}. `EPR.predict` returns the window as its `state`;
  `evaluate_policy`, `enjoy` and `record_video` pass it back with `episode_start`.

## Evaluation

Mean return **{mean:.2f} +/- {std:.2f}** (mean +/- std over {evaluation["n_eval_episodes"]} episodes, {deterministic}
actions), after {evaluation["num_timesteps"]} env steps of training. The numbers are in `results.json`; the evaluations
made during training and the monitor files are in `train_eval_metrics.zip`, and `replay.mp4` shows the agent.

## Usage (with sb3_epr and the RL Zoo)

```bash
pip install "sb3_epr[zoo]"
# download the model into logs/ (it is a pickle: allow it with TRUST_REMOTE_CODE=True), then run it
TRUST_REMOTE_CODE=True python -m sb3_epr.zoo load_from_hub --algo {algo} --env {env_id} -orga {organization} -f logs/
python -m sb3_epr.zoo enjoy --algo {algo} --env {env_id} -f logs/
python -m sb3_epr.zoo record_video --algo {algo} --env {env_id} -f logs/ -n 1000
```

In Python:

```python
import gymnasium as gym
from huggingface_sb3 import load_from_hub
from stable_baselines3.common.evaluation import evaluate_policy
from sb3_epr import EPR

# the zip is a pickle: load_from_hub asks for TRUST_REMOTE_CODE=True in the environment
checkpoint = load_from_hub("{repo_id}", "{repo_name}.zip")
model = EPR.load(checkpoint, buffer_size=2)  # acting needs no replay buffer
print(evaluate_policy(model, gym.make("{env_id}"), n_eval_episodes=10))  # passes the history window for you
```

## Training (with the RL Zoo)

```bash
python -m sb3_epr.zoo train --algo {algo} --env {env_id} -f logs/
# build this repository (model, config, video, this card) and upload it
python -m sb3_epr.zoo push_to_hub --algo {algo} --env {env_id} -f logs/ -orga {organization}
```

## Hyperparameters

```python
{pformat(dict(hyperparams))}
```
"""
    if env_kwargs:
        card += f"""
## Environment Arguments

```python
{pformat(dict(env_kwargs))}
```
"""
    return card, metadata


def evaluate(
    model: BaseAlgorithm, eval_env: VecEnv, n_eval_episodes: int, deterministic: bool, folder: pathlib.Path
) -> dict[str, Any]:
    """
    Evaluate the agent with SB3's ``evaluate_policy`` (the history window is passed as ``state``) and write
    ``results.json``.

    :param model: the trained model
    :param eval_env: the evaluation env
    :param n_eval_episodes: number of episodes
    :param deterministic: deterministic actions
    :param folder: where ``results.json`` goes
    :return: ``mean_reward``, ``std_reward``, ``is_deterministic``, ``n_eval_episodes``, ``eval_datetime``,
        ``num_timesteps``
    """
    mean_reward, std_reward = evaluate_policy(model, eval_env, n_eval_episodes, deterministic, return_episode_rewards=False)
    result: dict[str, Any] = dict(
        mean_reward=float(mean_reward),  # type: ignore[arg-type]
        std_reward=float(std_reward),  # type: ignore[arg-type]
        is_deterministic=deterministic,
        n_eval_episodes=n_eval_episodes,
        eval_datetime=datetime.datetime.now().isoformat(),
        num_timesteps=int(model.num_timesteps),
    )
    (folder / "results.json").write_text(json.dumps(result))
    return result


def record_replay(
    model: BaseAlgorithm, env: VecEnv, video_length: int, deterministic: bool, output: pathlib.Path
) -> pathlib.Path:
    """
    Record ``video_length`` steps of the agent into an MP4 (SB3's ``VecVideoRecorder``; the history window is
    passed as ``state``). The env must render ``rgb_array`` frames; it is closed afterwards.

    :param model: the trained model
    :param env: the env, made with ``render_mode="rgb_array"``
    :param video_length: number of steps
    :param deterministic: deterministic actions
    :param output: the MP4 to write
    :return: ``output``
    """
    with tempfile.TemporaryDirectory() as folder:
        recorder = VecVideoRecorder(env, folder, record_video_trigger=lambda step: step == 0, video_length=video_length)
        obs = recorder.reset()
        state = None
        episode_start = np.ones((recorder.num_envs,), dtype=bool)
        for _ in range(video_length):
            action, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)  # type: ignore[arg-type]
            obs, _, episode_start, _ = recorder.step(action)
        recorder.close()
        shutil.move(recorder.video_path, output)
    return output


def build_repository(
    model: BaseAlgorithm,
    algo: str,
    env_id: str,
    log_path: pathlib.Path,
    hyperparams: dict[str, Any],
    env_kwargs: dict[str, Any],
    eval_env: VecEnv,
    organization: str,
    repo_name: str,
    local_repo_path: pathlib.Path,
    deterministic: bool = True,
    n_eval_episodes: int = 10,
    video_length: int | None = 1000,
    model_path: str | os.PathLike | None = None,
) -> pathlib.Path:
    """
    Build the repository folder that ``push_to_hub`` uploads, the files of rl-zoo3's ``package_to_hub`` (see the
    module's docstring). Nothing is sent anywhere.

    :param model: the trained model, loaded with ``eval_env``
    :param algo: the rl-zoo3 name (``epr``)
    :param env_id: the env id
    :param log_path: the run's folder (``logs/epr/<env>_<id>``)
    :param hyperparams: the run's hyper-parameters
    :param env_kwargs: the env's keyword arguments
    :param eval_env: the evaluation env (``render_mode="rgb_array"`` for a video); closed when a video is recorded
    :param organization: the Hub user or organization
    :param repo_name: the repository's name
    :param local_repo_path: the folder that holds the repository folder
    :param deterministic: deterministic actions for the evaluation and the video
    :param n_eval_episodes: number of evaluation episodes
    :param video_length: length of the replay video in steps; None or 0 for no video
    :param model_path: the zip the model was loaded from: copied as it is (the model loaded to act has a 1- or
        2-transition replay buffer, which a re-saved zip would keep); None: ``model.save``
    :return: the repository folder, ``local_repo_path / repo_name``
    """
    from huggingface_hub.repocard import metadata_save
    from huggingface_sb3 import EnvironmentName

    env_name = EnvironmentName(env_id)
    folder = pathlib.Path(local_repo_path) / repo_name
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".gitattributes", "a+") as attributes:
        attributes.seek(0)
        if not any("*.mp4" in line for line in attributes):
            attributes.write("*.mp4 filter=lfs diff=lfs merge=lfs -text\n")
    for stale in ("vec_normalize.pkl", "replay.mp4"):
        (folder / stale).unlink(missing_ok=True)

    if model_path is not None:
        shutil.copyfile(model_path, folder / f"{repo_name}.zip")
    else:
        model.save(folder / repo_name)
    with zipfile.ZipFile(folder / f"{repo_name}.zip") as archive:
        archive.extractall(folder / repo_name)
    vec_normalize = unwrap_vec_normalize(eval_env)
    if vec_normalize is not None:
        vec_normalize.save(str(folder / "vec_normalize.pkl"))
        vec_normalize.training = False  # the statistics stay as trained
        vec_normalize.norm_reward = False  # returns in the env's own units
    for name in ("args.yml", "config.yml"):
        shutil.copy(log_path / env_name / name, folder / name)
    (folder / "env_kwargs.yml").write_text(yaml.dump(env_kwargs))
    with zipfile.ZipFile(folder / "train_eval_metrics.zip", "w") as archive:
        if (log_path / "evaluations.npz").is_file():
            archive.write(log_path / "evaluations.npz", arcname="evaluations.npz")
        for monitor in sorted(log_path.glob("*.csv")):
            archive.write(monitor, arcname=monitor.name)

    evaluation = evaluate(model, eval_env, n_eval_episodes, deterministic, folder)
    if video_length:
        record_replay(model, eval_env, video_length, deterministic, folder / "replay.mp4")
    card, metadata = generate_model_card(algo, model, organization, repo_name, env_id, evaluation, hyperparams, env_kwargs)
    (folder / "README.md").write_text(card, encoding="utf-8")
    metadata_save(folder / "README.md", metadata)  # the YAML header the Hub reads (tags, evaluation result)
    return folder


def upload_repository(folder: pathlib.Path, repo_id: str, commit_message: str, token: str | None = None) -> str:
    """
    Upload a repository folder to the Hub (creates the repository if needed; files already there and not in the
    folder are kept).

    :param folder: what :func:`build_repository` built
    :param repo_id: ``<organization>/<repo name>``
    :param commit_message: the commit message
    :param token: a Hub token (default: the one ``huggingface-cli login`` stored)
    :return: the repository's URL
    """
    from huggingface_hub import HfApi

    api = HfApi(token=token)
    url = api.create_repo(repo_id=repo_id, exist_ok=True)
    api.upload_folder(repo_id=repo_id, folder_path=str(folder), commit_message=commit_message)
    return str(url)


def add_to_local_cache(folder: pathlib.Path, repo_id: str, cache_dir: str | os.PathLike | None = None) -> pathlib.Path:
    """
    Store a repository folder in the local Hugging Face cache as a download of its ``main`` revision would, so that
    ``huggingface_hub.hf_hub_download`` (and ``load_from_hub``) finds it with ``HF_HUB_OFFLINE=1``.

    :param folder: the repository folder
    :param repo_id: ``<organization>/<repo name>``
    :param cache_dir: the cache (default: ``huggingface_hub``'s, ``HF_HUB_CACHE`` or ``~/.cache/huggingface/hub``)
    :return: the snapshot folder in the cache
    """
    from huggingface_hub import constants

    cache = pathlib.Path(cache_dir if cache_dir is not None else constants.HF_HUB_CACHE)
    files = sorted(p for p in pathlib.Path(folder).rglob("*") if p.is_file())
    digest = hashlib.sha1()
    for path in files:
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0" + path.read_bytes())
    revision = digest.hexdigest()
    repo_cache = cache / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo_cache / "snapshots" / revision
    shutil.rmtree(snapshot, ignore_errors=True)
    for path in files:
        target = snapshot / path.relative_to(folder)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target)
    (repo_cache / "refs").mkdir(parents=True, exist_ok=True)
    (repo_cache / "refs" / "main").write_text(revision)
    return snapshot


def _push_parser() -> argparse.ArgumentParser:
    from rl_zoo3.utils import StoreDict

    parser = argparse.ArgumentParser("sb3_epr.zoo push_to_hub", description="Build an agent's Hub repository, upload it.")
    parser.add_argument("--env", help="Environment ID", type=str, required=True)
    parser.add_argument("-f", "--folder", help="Log folder", type=str, required=True)
    parser.add_argument("--algo", help="RL Algorithm", type=str, default=zoo_scripts.ALGO_NAME)
    parser.add_argument("-n", "--n-timesteps", help="Number of timesteps for the video recording", default=1000, type=int)
    parser.add_argument("--num-threads", help="Number of threads for PyTorch (-1 to use default)", default=-1, type=int)
    parser.add_argument("--n-envs", help="Number of environments", default=1, type=int)
    parser.add_argument("--exp-id", help="Experiment ID (default: 0: latest, -1: no exp folder)", default=0, type=int)
    parser.add_argument("--verbose", help="Verbose mode (0: no output, 1: INFO)", default=1, type=int)
    parser.add_argument("--no-render", action="store_true", default=False, help="Do not record a replay video")
    parser.add_argument("--deterministic", action="store_true", default=False, help="Use deterministic actions")
    parser.add_argument("--device", help="PyTorch device to be use (ex: cpu, cuda...)", default="auto", type=str)
    parser.add_argument("--load-best", action="store_true", default=False, help="Load the best model instead of the last")
    parser.add_argument("--load-checkpoint", type=int, help="Load the checkpoint of this many timesteps")
    parser.add_argument("--load-last-checkpoint", action="store_true", default=False, help="Load the last checkpoint")
    parser.add_argument("--stochastic", action="store_true", default=False, help="Use stochastic actions")
    parser.add_argument("--seed", help="Random generator seed", type=int, default=0)
    parser.add_argument("--env-kwargs", type=str, nargs="+", action=StoreDict, help="Keyword arguments of the env")
    parser.add_argument("-orga", "--organization", help="Huggingface hub organization", type=str, required=True)
    parser.add_argument("-name", "--repo-name", help="Huggingface hub repository name, by default 'algo-env'", type=str)
    parser.add_argument("-m", "--commit-message", help="Commit message", default="Initial commit", type=str)
    # this launcher's own
    parser.add_argument("--n-eval-episodes", help="Number of evaluation episodes", default=10, type=int)
    parser.add_argument("--local-repo-path", help="Where the repository folder is built", default="hub", type=str)
    parser.add_argument("--no-upload", action="store_true", default=False, help="Build the folder, do not upload it")
    parser.add_argument(
        "--local-cache",
        nargs="?",
        const="",
        default=None,
        metavar="DIR",
        help="Also store the folder in the local Hugging Face cache (default: HF_HUB_CACHE), for HF_HUB_OFFLINE=1",
    )
    return parser


def push_to_hub(argv: Sequence[str]) -> pathlib.Path:
    """
    ``python -m sb3_epr.zoo push_to_hub``: load a trained agent from rl-zoo3's log folder, build its repository
    folder (:func:`build_repository`) and upload it (:func:`upload_repository`) unless ``--no-upload``.

    :param argv: rl-zoo3's ``push_to_hub`` arguments, plus ``--no-upload``, ``--local-cache [DIR]``,
        ``--local-repo-path DIR`` and ``--n-eval-episodes N``
    :return: the repository folder
    """
    import torch as th
    from huggingface_sb3 import EnvironmentName, ModelName
    from rl_zoo3 import ALGOS
    from rl_zoo3.utils import create_test_env, get_model_path, get_saved_hyperparams
    from stable_baselines3.common.utils import set_random_seed

    args = _push_parser().parse_args(argv)
    if args.algo not in ALGOS:
        raise ValueError(f"--algo {args.algo}: unknown algorithm, expected one of {sorted(ALGOS)}")
    if args.n_eval_episodes < 1:
        raise ValueError(f"--n-eval-episodes must be at least 1, got {args.n_eval_episodes}")
    env_name = EnvironmentName(args.env)
    _, model_path, log_path = get_model_path(
        args.exp_id, args.folder, args.algo, env_name, args.load_best, args.load_checkpoint, args.load_last_checkpoint
    )
    print(f"Loading {model_path}")
    set_random_seed(args.seed)
    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)
    hyperparams, stats_path = get_saved_hyperparams(os.path.join(log_path, env_name), test_mode=True)
    env_kwargs: dict[str, Any] = {}
    args_path = pathlib.Path(log_path, env_name, "args.yml")
    if args_path.is_file():
        saved = yaml.load(args_path.read_text(), Loader=yaml.UnsafeLoader)
        env_kwargs = dict(saved.get("env_kwargs") or {})
    if args.env_kwargs is not None:
        env_kwargs.update(args.env_kwargs)
    video = not args.no_render and args.n_timesteps > 0
    make_kwargs = {**env_kwargs, "render_mode": "rgb_array"} if video else env_kwargs
    eval_env = create_test_env(
        env_name.gym_id,
        n_envs=args.n_envs,
        stats_path=stats_path,
        seed=args.seed,
        log_dir=None,
        should_render=video,
        hyperparams=deepcopy(hyperparams),
        env_kwargs=make_kwargs,
    )
    load_kwargs: dict[str, Any] = dict(seed=args.seed)
    if args.algo in OFF_POLICY_ALGOS:  # acting needs no replay buffer (EPR's zoo entry loads without one)
        load_kwargs.update(buffer_size=1, optimize_memory_usage=False)
    model = ALGOS[args.algo].load(model_path, env=eval_env, device=args.device, **load_kwargs)
    model_name = ModelName(args.algo, env_name)
    repo_name = args.repo_name or str(model_name)
    folder = build_repository(
        model,
        args.algo,
        env_name.gym_id,
        pathlib.Path(log_path),
        hyperparams,
        env_kwargs,
        eval_env,
        args.organization,
        repo_name,
        pathlib.Path(args.local_repo_path),
        deterministic=not args.stochastic,
        n_eval_episodes=args.n_eval_episodes,
        video_length=args.n_timesteps if video else None,
        model_path=model_path,
    )
    repo_id = f"{args.organization}/{repo_name}"
    print(f"Built the repository {repo_id} in {folder}")
    if args.local_cache is not None:
        snapshot = add_to_local_cache(folder, repo_id, args.local_cache or None)
        print(f"Stored it in the local Hugging Face cache: {snapshot}")
    if args.no_upload:
        print("--no-upload: not uploading")
        return folder
    print(f"Uploading to {repo_id}, make sure to have the rights")
    url = upload_repository(folder, repo_id, args.commit_message)
    print(f"Your model is pushed to the hub. You can view your model here: {url}")
    return folder


def download_from_hub(
    algo: str,
    env_id: str,
    exp_id: int,
    folder: str | os.PathLike,
    organization: str,
    repo_name: str | None = None,
    force: bool = False,
) -> pathlib.Path:
    """
    Download an agent's repository files into rl-zoo3's log layout (as rl-zoo3's ``download_from_hub``, which
    stops on a repository without ``vec_normalize.pkl`` with recent ``huggingface_hub`` releases).

    :param algo: the rl-zoo3 name (``epr``)
    :param env_id: the env id
    :param exp_id: the run id to write (0: one more than the latest)
    :param folder: the log folder (``logs``)
    :param organization: the Hub user or organization
    :param repo_name: the repository's name (default: ``<algo>-<env>``)
    :param force: replace the run folder if it exists
    :return: the run folder
    :raises FileExistsError: when the run folder exists and ``force`` is False
    """
    from huggingface_hub.errors import EntryNotFoundError
    from huggingface_sb3 import EnvironmentName, ModelName, load_from_hub
    from rl_zoo3.utils import get_latest_run_id

    env_name = EnvironmentName(env_id)
    model_name = ModelName(algo, env_name)
    repo_id = f"{organization}/{repo_name or model_name}"
    print(f"Downloading from https://huggingface.co/{repo_id}")
    checkpoint = load_from_hub(repo_id, f"{repo_name or model_name}.zip")
    files = {name: load_from_hub(repo_id, name) for name in REPOSITORY_FILES}
    try:
        files["vec_normalize.pkl"] = load_from_hub(repo_id, "vec_normalize.pkl")
    except EntryNotFoundError:
        print("No normalization file")

    if exp_id == 0:
        exp_id = get_latest_run_id(os.path.join(folder, algo), env_name) + 1
    log_path = pathlib.Path(folder, algo, f"{env_name}_{exp_id}" if exp_id > 0 else "")
    if log_path.is_dir():
        if not force:
            raise FileExistsError(f"The folder {log_path} already exists: pass --force to replace it, or --exp-id 0")
        print(f"The folder {log_path} already exists, overwriting")
        shutil.rmtree(log_path)
    print(f"Saving to {log_path}")
    config_folder = log_path / env_name
    config_folder.mkdir(parents=True)
    shutil.copy(checkpoint, log_path / f"{env_name}.zip")
    for name in ("args.yml", "config.yml", "env_kwargs.yml"):
        shutil.copy(files[name], config_folder / name)
    if "vec_normalize.pkl" in files:
        shutil.copy(files["vec_normalize.pkl"], config_folder / "vecnormalize.pkl")  # where rl-zoo3 looks for it
    with zipfile.ZipFile(files["train_eval_metrics.zip"]) as archive:
        archive.extractall(log_path)
    return log_path


def load_from_hub(argv: Sequence[str]) -> pathlib.Path:
    """
    ``python -m sb3_epr.zoo load_from_hub``: :func:`download_from_hub` with rl-zoo3's ``load_from_hub`` arguments.

    :param argv: the arguments
    :return: the run folder
    """
    parser = argparse.ArgumentParser("sb3_epr.zoo load_from_hub", description="Download an agent from the Hub.")
    parser.add_argument("--env", help="environment ID", type=str, required=True)
    parser.add_argument("-f", "--folder", help="Log folder", type=str, required=True)
    parser.add_argument("-orga", "--organization", help="Huggingface hub organization", default="sb3")
    parser.add_argument("-name", "--repo-name", help="Huggingface hub repository name, by default 'algo-env_id'", type=str)
    parser.add_argument("--algo", help="RL Algorithm", type=str, default=zoo_scripts.ALGO_NAME)
    parser.add_argument("--exp-id", help="Experiment ID (default: 0: latest, -1: no exp folder)", default=0, type=int)
    parser.add_argument("--verbose", help="Verbose mode (0: no output, 1: INFO)", default=1, type=int)
    parser.add_argument("--force", action="store_true", default=False, help="Allow overwriting the run folder")
    args = parser.parse_args(argv)
    return download_from_hub(args.algo, args.env, args.exp_id, args.folder, args.organization, args.repo_name, args.force)
