"""
Overhead of the benchmark grid (``benchmarks.compare`` on Ray) over running the same runs by hand.

    python -m benchmarks.grid_overhead --steps 3000 --seeds 0 1

"By hand" is what a user would type: one ``python -m sb3_epr.zoo train ...`` process per run, one after the other
(the arguments are built by ``compare.zoo_arguments``, so both sides run exactly the same rl-zoo3 runs). "Grid" is
one ``python -m benchmarks.compare`` process on a fresh local Ray instance with ``--num-cpus 1`` (runs one at a
time, like the sequence by hand), timed from start to exit: Ray start-up and shutdown, scheduling, result files,
the rliable summary and the plots are all counted. Overhead = (grid - by hand) / by hand. The two sides run one
after the other on the same machine; the order is ``--order`` (default: by hand first).

It prints a table and writes ``benchmarks/results/grid_overhead.json``.
"""

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

from benchmarks import compare

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def by_hand(specs: list[dict], log_root: pathlib.Path) -> tuple[float, list[float]]:
    """
    Run each spec as its own ``python -m sb3_epr.zoo train`` process, sequentially.

    :param specs: the runs (``benchmarks.compare`` specs)
    :param log_root: the folder of the runs' rl-zoo3 logs
    :return: the total wall time and each process's wall time
    """
    start = time.perf_counter()
    each = []
    for spec in specs:
        log_folder = log_root / compare.run_key(spec["algo"], spec["env"], spec["seed"])
        command = [sys.executable, "-m", "sb3_epr.zoo", *compare.zoo_arguments(spec, str(log_folder))]
        run_start = time.perf_counter()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=compare.ROOT)
        each.append(time.perf_counter() - run_start)
        compare.read_evaluations(str(log_folder), spec)  # the run wrote its learning curve
    return time.perf_counter() - start, each


def on_grid(args: argparse.Namespace, out: pathlib.Path) -> float:
    """
    Run the same runs with ``python -m benchmarks.compare`` (local Ray, one run at a time).

    :param args: the command-line arguments (the grid)
    :param out: the grid's results folder
    :return: its wall time
    """
    command = [
        sys.executable,
        "-m",
        "benchmarks.compare",
        "--algos",
        *args.algos,
        "--envs",
        *args.envs,
        "--seeds",
        *map(str, args.seeds),
        "--steps",
        str(args.steps),
        "--eval-freq",
        str(args.eval_freq),
        "--eval-episodes",
        str(args.eval_episodes),
        "--num-cpus",
        "1",
        "--out",
        str(out),
    ]
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=compare.ROOT)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["epr", "sac"])
    parser.add_argument("--envs", nargs="+", default=["Pendulum-v1"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--eval-freq", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--order", choices=["hand-first", "grid-first"], default="hand-first")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "grid_overhead.json")
    parser.add_argument(
        "--grid-out", type=pathlib.Path, default=None, help="results folder of the grid side (default: a temporary one)"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        base = dict(
            steps=args.steps,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            epr_config=str(compare.CONFIGS / "epr.yml"),
            params=[],
            threads=1,
            device="auto",
        )
        specs = [dict(algo=a, env=e, seed=s, **base) for a, e, s in compare.grid(args.algos, args.envs, args.seeds)]
        grid_out = args.grid_out or root / "grid"
        if args.grid_out is not None and any(
            (grid_out / "runs" / f"{compare.run_key(s['algo'], s['env'], s['seed'])}.json").exists() for s in specs
        ):
            raise SystemExit(f"{grid_out} already holds some of these runs: the grid would not recompute them")
        if args.order == "hand-first":
            hand, hand_each = by_hand(specs, root / "hand")
            grid = on_grid(args, grid_out)
        else:
            grid = on_grid(args, grid_out)
            hand, hand_each = by_hand(specs, root / "hand")
        keys = {compare.run_key(s["algo"], s["env"], s["seed"]) for s in specs}
        runs_sum = sum(json.loads((grid_out / "runs" / f"{key}.json").read_text())["wall_s"] for key in keys)
        # where the grid's time went, as compare.py measured it (Ray start-up, the runs, shutdown, summary, plots)
        breakdown = json.loads((grid_out / "compare.json").read_text())["wall_s"]
    overhead = 100.0 * (grid - hand) / hand
    report = {
        "config": {k: v for k, v in vars(args).items() if k != "out"},
        "n_runs": len(specs),
        "by_hand_s": hand,
        "by_hand_each_s": hand_each,
        "grid_s": grid,
        "grid_runs_sum_s": runs_sum,
        "grid_breakdown_s": breakdown,
        "grid_fixed_s": grid - breakdown.get("runs_s", 0.0),
        "overhead_percent": overhead,
        "load_average_1_5_15_min_at_end": list(os.getloadavg()),
        "machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} CPUs".strip(),
        "command": "python -m benchmarks.grid_overhead " + " ".join(sys.argv[1:]),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, default=str))
    print(f"{'runs':>5s} {'by hand s':>10s} {'grid s':>8s} {'runs inside grid s':>19s} {'overhead %':>11s}")
    print(f"{len(specs):5d} {hand:10.1f} {grid:8.1f} {runs_sum:19.1f} {overhead:11.1f}")
    print("grid breakdown (s): " + ", ".join(f"{k} {v:.1f}" for k, v in breakdown.items()))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
