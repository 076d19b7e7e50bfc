"""
Exploration benchmark: EPR with and without the elliptical bonus (UCB, eq. 19) on MountainCarContinuous-v0.

Prints a table, writes ``benchmarks/results/exploration.json`` (after every run, so a partial grid is kept) and
``benchmarks/results/exploration.png`` (learning curves).

    .venv/bin/python benchmarks/exploration.py --steps 50000 --seeds 0 1 2
"""

import argparse
import json
import pathlib
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_epr  # noqa: F401  (registers the DMC ids)
from sb3_epr import EPR

RESULTS = pathlib.Path(__file__).parent / "results"
# Small networks so that a 2-core CPU runs the grid (see the README)
CONFIG = dict(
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


def run(env_id: str, seed: int, bonus_coef: float, steps: int, eval_every: int, eval_episodes: int) -> dict:
    model = EPR("MlpPolicy", make_env(env_id), seed=seed, bonus_coef=bonus_coef, **CONFIG)
    eval_env = make_env(env_id)
    eval_env.reset(seed=1000 + seed)
    curve, start = [], time.perf_counter()
    for done in range(eval_every, steps + 1, eval_every):
        model.learn(eval_every, reset_num_timesteps=False)
        mean, std = evaluate_policy(model, eval_env, n_eval_episodes=eval_episodes, deterministic=True)
        train_returns = [info["r"] for info in model.ep_info_buffer]
        curve.append(dict(steps=done, eval_return=float(mean), eval_std=float(std),
                          best_train_return=float(max(train_returns)) if train_returns else None))
        print(f"  {env_id} seed={seed} beta={bonus_coef} steps={done} eval={mean:.1f}", flush=True)
    return dict(env=env_id, seed=seed, bonus_coef=bonus_coef, curve=curve, seconds=time.perf_counter() - start,
                final_eval=curve[-1]["eval_return"], best_eval=max(p["eval_return"] for p in curve))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="MountainCarContinuous-v0")
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--bonus-coef", type=float, default=5.0)
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--goal", type=float, default=90.0)
    parser.add_argument("--out", default=str(RESULTS / "exploration"))
    parser.add_argument("--only-beta", type=float, default=None, help="run one setting only (e.g. to split the grid)")
    parser.add_argument("--train-freq", type=int, default=CONFIG["train_freq"])
    args = parser.parse_args()
    CONFIG["train_freq"] = args.train_freq
    th.set_num_threads(1)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runs = []
    for seed in args.seeds:
        for beta in (args.bonus_coef, 0.0) if args.only_beta is None else (args.only_beta,):
            runs.append(run(args.env, seed, beta, args.steps, args.eval_every, args.eval_episodes))
            summary = dict(config={**CONFIG, "env": args.env, "steps": args.steps, "goal": args.goal}, runs=runs)
            out.with_suffix(".json").write_text(json.dumps(summary, indent=1))

    print(f"\n{'setting':<14}{'seed':>5}{'final eval':>12}{'best eval':>11}{'reached goal':>14}{'minutes':>9}")
    for r in runs:
        name = f"beta={r['bonus_coef']:g}"
        print(f"{name:<14}{r['seed']:>5}{r['final_eval']:>12.1f}{r['best_eval']:>11.1f}"
              f"{r['best_eval'] > args.goal!s:>14}{r['seconds'] / 60:>9.1f}")
    for beta in (args.bonus_coef, 0.0):
        hits = sum(r["best_eval"] > args.goal for r in runs if r["bonus_coef"] == beta)
        n = sum(r["bonus_coef"] == beta for r in runs)
        print(f"beta={beta:g}: goal (eval return > {args.goal:g}) reached in {hits}/{n} seeds")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in runs:
        xs = [p["steps"] for p in r["curve"]]
        ys = [p["eval_return"] for p in r["curve"]]
        ax.plot(xs, ys, color="C0" if r["bonus_coef"] else "C1", alpha=0.8,
                label=f"beta={r['bonus_coef']:g}" if r["seed"] == runs[0]["seed"] else None)
    ax.axhline(args.goal, ls="--", color="gray")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (deterministic)")
    ax.set_title(f"EPR on {args.env}: bonus vs none, seeds {args.seeds}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=100)


if __name__ == "__main__":
    main()
