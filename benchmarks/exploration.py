"""
Exploration benchmark: EPR with and without the elliptical bonus (UCB, eq. 19) on MountainCarContinuous-v0.

Every run is evaluated with the shared protocol (:class:`benchmarks.protocol.EvalProtocol`: deterministic, every
``--eval-freq`` steps over ``--eval-episodes`` episodes; the run is trained in chunks of ``--eval-freq`` steps).
Prints a table, writes ``benchmarks/results/exploration.json`` (:class:`benchmarks.protocol.RunResult` records,
after every run, so a partial grid is kept) and ``benchmarks/results/exploration.png`` (learning curves, IQM over
seeds with 95% CIs).

    python -m benchmarks.exploration --steps 50000 --seeds 0 1 2
"""

import pathlib
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import sb3_epr  # noqa: F401  (registers the DMC ids)
from benchmarks.protocol import EvalProtocol, RunResult, arguments, group_runs, plot_curves, print_table
from benchmarks.protocol import save_results, seed_statistics
from sb3_epr import EPR

RESULTS = pathlib.Path(__file__).parent / "results"
# Small networks so that a 2-core CPU runs the grid (see the README)
CONFIG: dict[str, Any] = dict(
    learning_starts=1000,
    batch_size=128,
    ent_coef=0.1,  # fixed, as rl-zoo's SAC for this env: the auto-tuned one starts at 1 and drowns the bonus
    train_freq=4,
    gradient_steps=1,
    embedding_dim=32,
    n_random_features=128,
    policy_kwargs=dict(net_arch=dict(pi=[64, 64], f=[64, 64], g=[64, 64], qf=[64])),
)


def make_env(env_id: str) -> gym.Env:
    """The env with its Box observations rescaled to [-1, 1] from the space's bounds (MountainCar's velocity spans
    only +-0.07, which an unnormalised MLP barely sees)."""
    env = gym.make(env_id)
    space = env.observation_space
    if isinstance(space, gym.spaces.Box) and np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high)):
        env = gym.wrappers.RescaleObservation(env, -np.ones_like(space.low), np.ones_like(space.high))
    return env


def run(env_id: str, seed: int, bonus_coef: float, steps: int, eval_freq: int, eval_episodes: int) -> RunResult:
    """
    One run: EPR trained in chunks of ``eval_freq`` steps, each followed by one evaluation of the shared protocol.

    :param env_id: the env
    :param seed: seed of the algorithm (the eval env is reset once with ``1000 + seed``)
    :param bonus_coef: beta (0: no bonus)
    :param steps: env steps
    :param eval_freq: steps between two evaluations
    :param eval_episodes: episodes per evaluation
    :return: the run; ``extra`` holds each evaluation's std and the best training return so far
    """
    model = EPR("MlpPolicy", make_env(env_id), seed=seed, bonus_coef=bonus_coef, **CONFIG)
    eval_env = make_env(env_id)
    eval_env.reset(seed=1000 + seed)
    best_train: list[float | None] = []

    def on_eval(done: int, mean: float, std: float) -> None:
        train_returns = [info["r"] for info in model.ep_info_buffer or []]
        best_train.append(float(max(train_returns)) if train_returns else None)
        print(f"  {env_id} seed={seed} beta={bonus_coef} steps={done} eval={mean:.1f}", flush=True)

    start = time.perf_counter()
    timesteps, means, stds = EvalProtocol(eval_freq, eval_episodes).learn_and_evaluate(
        lambda n: model.learn(n, reset_num_timesteps=False), model, eval_env, steps, on_eval
    )
    return RunResult(
        algo=setting(bonus_coef),
        env=env_id,
        seed=seed,
        timesteps=timesteps,
        mean_returns=means,
        wall_s=time.perf_counter() - start,
        config={"bonus_coef": bonus_coef, "steps": steps, "eval_freq": eval_freq, "eval_episodes": eval_episodes},
        extra={"eval_std": stds, "best_train_return": best_train},
    )


def setting(bonus_coef: float) -> str:
    """
    The name of a setting in tables, plots and run keys.

    :param bonus_coef: beta
    """
    return f"beta={bonus_coef:g}"


def summarize(runs: dict[str, RunResult], goal: float) -> list[dict[str, Any]]:
    """
    One row per setting: the seeds that reached the goal (best evaluation above ``goal``), and
    :func:`~benchmarks.protocol.seed_statistics` of its runs.

    :param runs: the runs, keyed ``beta=B@seed``
    :param goal: the return that counts as reaching the goal
    """
    rows = []
    for name, group in group_runs(runs.values()).items():
        rows.append(
            {
                "setting": name,
                "bonus_coef": group[0].config["bonus_coef"],
                "goal": goal,
                "reached_goal": sum(max(r.mean_returns) > goal for r in group),
                **seed_statistics(group),
            }
        )
    return rows


def main() -> None:
    parser = arguments(__doc__, steps=50_000, seeds=[0, 1, 2], eval_freq=5000, eval_episodes=3, out=RESULTS / "exploration")
    parser.add_argument("--env", default="MountainCarContinuous-v0")
    parser.add_argument("--bonus-coef", type=float, default=5.0)
    parser.add_argument("--goal", type=float, default=90.0)
    parser.add_argument("--only-beta", type=float, default=None, help="run one setting only (e.g. to split the grid)")
    parser.add_argument("--train-freq", type=int, default=CONFIG["train_freq"])
    args = parser.parse_args()
    CONFIG["train_freq"] = args.train_freq
    th.set_num_threads(1)
    out = pathlib.Path(args.out)
    runs: dict[str, RunResult] = {}
    config = {**CONFIG, "env": args.env, "steps": args.steps, "goal": args.goal}
    for seed in args.seeds:
        for beta in (args.bonus_coef, 0.0) if args.only_beta is None else (args.only_beta,):
            runs[f"{setting(beta)}@{seed}"] = run(args.env, seed, beta, args.steps, args.eval_freq, args.eval_episodes)
            save_results(out.with_suffix(".json"), runs, summarize(runs, args.goal), config=config)

    rows = [
        {"setting": r.algo, "seed": r.seed, "final eval": r.mean_returns[-1], "best eval": max(r.mean_returns),
         "reached goal": max(r.mean_returns) > args.goal, "minutes": r.wall_s / 60}
        for r in runs.values()
    ]  # fmt: skip
    print_table(rows, list(rows[0]) if rows else [])
    for row in summarize(runs, args.goal):
        print(f"{row['setting']}: goal (eval return > {args.goal:g}) reached in {row['reached_goal']}/{row['seeds']} seeds")
    plot_curves(
        {f"EPR on {args.env}, seeds {args.seeds}": group_runs(runs.values())},
        out.with_suffix(".png"),
        references={f"goal {args.goal:g}": args.goal},
    )


if __name__ == "__main__":
    main()
