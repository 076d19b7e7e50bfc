"""
Cost of the elliptical bonus per EPR update, at n = 256 and n = 1024 (default sizes otherwise, Pendulum-v1, 1 thread).

For each n it times train() without the bonus and with it (the callback attached, Sigma built), interleaved
``--repeats`` times, and times one rebuild of Sigma (buffer pass + Cholesky), amortised over K updates.
Prints a table and writes ``benchmarks/results/bonus_cost.json``.

    .venv/bin/python benchmarks/bonus_cost.py
"""

import argparse
import json
import pathlib
import time

import numpy as np
import torch as th

from sb3_epr import EPR
from sb3_epr.common.bonus import OptimismBonusCallback

RESULTS = pathlib.Path(__file__).parent / "results"


def timed_train(model: EPR, updates: int) -> float:
    start = time.perf_counter()
    model.train(updates, model.batch_size)
    return (time.perf_counter() - start) / updates


def measure(n: int, updates: int, repeats: int, refresh_interval: int) -> dict:
    model = EPR("MlpPolicy", "Pendulum-v1", n_random_features=n, learning_starts=1000, seed=0,
                bonus_refresh_interval=refresh_interval)
    model.learn(1001)  # fills the buffer with 1001 transitions
    callback = OptimismBonusCallback(bonus_coef=1.0)
    callback.init_callback(model)
    start = time.perf_counter()
    callback.refresh()
    rebuild = time.perf_counter() - start
    hook = model.reward_bonus
    plain, bonus = [], []
    for _ in range(repeats):
        model.reward_bonus, model.bonus_coef_value = None, 0.0
        plain.append(timed_train(model, updates))
        model.reward_bonus, model.bonus_coef_value = hook, 1.0
        bonus.append(timed_train(model, updates))
    t_plain, t_bonus = float(np.median(plain)), float(np.median(bonus))
    # the hook alone, on a batch of phi
    phi = th.rand(model.batch_size, n)
    start = time.perf_counter()
    for _ in range(50):
        callback.bonus(phi)
    solve = (time.perf_counter() - start) / 50
    amortised = rebuild / refresh_interval
    return dict(n=n, update_s=t_plain, update_with_bonus_s=t_bonus, solve_s=solve, rebuild_s=rebuild,
                refresh_interval=refresh_interval,
                overhead_measured=(t_bonus - t_plain + amortised) / t_plain,
                overhead_solve=(solve + amortised) / t_plain)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--updates", type=int, default=25)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--refresh-interval", type=int, default=1000)
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = [measure(n, args.updates, args.repeats, args.refresh_interval) for n in args.sizes]
    print(f"{'n':>6}{'update ms':>11}{'+bonus ms':>11}{'solve ms':>10}{'rebuild ms':>12}"
          f"{'overhead (train)':>18}{'overhead (solve)':>18}")
    for r in rows:
        print(f"{r['n']:>6}{r['update_s'] * 1e3:>11.2f}{r['update_with_bonus_s'] * 1e3:>11.2f}{r['solve_s'] * 1e3:>10.2f}"
              f"{r['rebuild_s'] * 1e3:>12.1f}{r['overhead_measured']:>18.1%}{r['overhead_solve']:>18.1%}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bonus_cost.json").write_text(json.dumps(dict(args=vars(args), rows=rows), indent=1))


if __name__ == "__main__":
    main()
