"""
Train EPR on a small POMDP, evaluate it, save it and say where: ``python -m sb3_epr.quickstart``.

By default: ``PendulumNoVel-v1`` (Pendulum with its angular velocity masked, so one observation does not tell the
state) with a history window of L = 4, for 6,000 env steps, less than a third of the 20k-step runs of the learning
benchmark (which took 489.5 to 1199.8 s each with one torch thread on this project's shared 2-core VM). In the
learning benchmark (``benchmarks/results/learning/runs/*__PendulumNoVel-v1__*.json``, 3 seeds, 5 evaluation
episodes) EPR at these defaults scored -153.9, -169.6 and -170.9 at 6,000 steps (-1163.9, -845.9 and -873.6 at
4,000), where SAC without history scored -955.4, -1083.8 and -1308.1. The evaluation passes the window (``state``)
back to ``predict``, as ``evaluate_policy`` does.

    python -m sb3_epr.quickstart --env PendulumNoVel-v1 --history-length 4 --steps 20000
    python -m sb3_epr.quickstart --env Pendulum-v1 --history-length 1
"""

import argparse
import pathlib

import gymnasium as gym
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_epr import EPR


def main() -> None:
    """Train, evaluate and save EPR with the command line's settings."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="PendulumNoVel-v1", help="a gymnasium id with a Box action space")
    parser.add_argument("--steps", type=int, default=6_000, help="env steps to train for")
    parser.add_argument("--history-length", type=int, default=4, help="L, the window of the history encoder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("epr_quickstart"), help="where to save")
    args = parser.parse_args()

    model = EPR("MlpPolicy", args.env, history_length=args.history_length, seed=args.seed, verbose=0)
    model.learn(args.steps, progress_bar=True)
    mean, std = evaluate_policy(
        model, gym.make(args.env), n_eval_episodes=args.eval_episodes, deterministic=True  # type: ignore[arg-type]
    )
    model.save(args.out)
    print(f"EPR on {args.env} after {args.steps} steps: mean return {mean:.1f} +/- {std:.1f} ({args.eval_episodes} episodes)")
    print(f"saved the model to {args.out.with_suffix('.zip').resolve()}")


if __name__ == "__main__":
    main()
