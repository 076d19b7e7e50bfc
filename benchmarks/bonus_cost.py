"""
Cost of the elliptical bonus per EPR update, at n = 256 and n = 1024 (default sizes otherwise, Pendulum-v1, 1 thread).

For each n it times train() without the bonus and with it (the callback attached, Sigma built) in ``--rounds``
paired blocks of ``--updates`` updates, in CPU time of this process (one torch thread, so the other processes of a
shared machine do not count), and takes the median of the per-round ratios; one rebuild of Sigma (buffer pass +
Cholesky) is timed apart and amortised over K updates. A last row repeats n = 1024 at the paper's network sizes
(f, g 1024 x 3, W3 1024, d = 256: what n = 1024 goes with, see ``zoo_configs/epr_paper.yml``).
Prints a table and writes ``benchmarks/results/bonus_cost.json``.

    .venv/bin/python -m benchmarks.bonus_cost
"""

import pathlib
import time

import numpy as np
import torch as th

from benchmarks.protocol import arguments, paper_critic, print_table, write_json
from benchmarks.speed import PAPER_EPR  # the paper's network sizes, in one place
from sb3_epr import EPR
from sb3_epr.common.bonus import ConfidenceBonusCallback

RESULTS = pathlib.Path(__file__).parent / "results"


def timed_train(model: EPR, updates: int) -> float:
    """CPU seconds of this process per update (1 torch thread: other processes on the machine do not count)."""
    start = time.process_time()
    model.train(updates, model.batch_size)
    return (time.process_time() - start) / updates


def measure(n: int, updates: int, rounds: int, refresh_interval: int, paper: bool = False) -> dict:
    """:param paper: the paper's network sizes (speed.py's PAPER_EPR, n = 1024) instead of the CPU defaults"""
    sizes = {**PAPER_EPR, "n_random_features": n} if paper else {"n_random_features": n}
    model = EPR("MlpPolicy", "Pendulum-v1", learning_starts=1000, seed=0, bonus_refresh_interval=refresh_interval,
                **paper_critic(**sizes))  # Sigma needs one phi: the heads share f
    model.learn(1001)  # fills the buffer with 1001 transitions
    callback = ConfidenceBonusCallback(bonus_coef=1.0)
    with model.bonus_state.mode_scope("optimistic"):  # train() by hand, as learn() runs it (UCB)
        callback.init_callback(model)  # attaches Sigma to the model, beta = 1
        rebuilds = []
        for _ in range(3):
            start = time.process_time()
            callback.refresh()
            rebuilds.append(time.process_time() - start)
        rebuild = float(np.median(rebuilds))
        betas = {"plain": 0.0, "bonus": 1.0}  # beta = 0: train() reads no bonus at all
        times: dict[str, list[float]] = {"plain": [], "bonus": []}
        timed_train(model, updates)  # warm-up
        for round_index in range(rounds):
            # paired blocks, the order alternating from round to round so that drifts cancel
            order = ("plain", "bonus") if round_index % 2 == 0 else ("bonus", "plain")
            for name in order:
                model.bonus_state.set_beta(betas[name])
                times[name].append(timed_train(model, updates))
    ratios = np.array(times["bonus"]) / np.array(times["plain"])
    t_plain, t_bonus = float(np.median(times["plain"])), float(np.median(times["bonus"]))
    # b alone, on a batch of phi
    bonus = model.elliptical_bonus
    assert bonus is not None
    phi = th.rand(model.batch_size, n)
    start = time.process_time()
    for _ in range(50):
        bonus(phi)
    solve = (time.process_time() - start) / 50
    amortised = rebuild / refresh_interval
    return dict(n=n, sizes="paper" if paper else "default",
                update_s=t_plain, update_with_bonus_s=t_bonus, solve_s=solve, rebuild_s=rebuild,
                refresh_interval=refresh_interval, ratio_per_round=ratios.tolist(),
                overhead_measured=float(np.median(ratios)) - 1 + amortised / t_plain,
                overhead_solve=(solve + amortised) / t_plain)


def main() -> None:
    parser = arguments(__doc__, out=RESULTS / "bonus_cost.json")
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--updates", type=int, default=10, help="updates per timed block")
    parser.add_argument("--rounds", type=int, default=20, help="paired (plain, bonus) blocks per size")
    parser.add_argument("--refresh-interval", type=int, default=1000)
    parser.add_argument("--paper-rounds", type=int, default=6, help="rounds of the paper-size row (0: skip it)")
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = [measure(n, args.updates, args.rounds, args.refresh_interval) for n in args.sizes]
    if args.paper_rounds > 0:  # n = 1024 is what the paper's sizes pair with (zoo_configs/epr_paper.yml)
        rows.append(measure(1024, args.updates, args.paper_rounds, args.refresh_interval, paper=True))
    times = ["update_s", "update_with_bonus_s", "solve_s", "rebuild_s"]
    shown = [{**r, **{key.removesuffix("_s") + " ms": 1e3 * r[key] for key in times}} for r in rows]
    columns = ["sizes", "n", *(key.removesuffix("_s") + " ms" for key in times), "overhead_measured", "overhead_solve"]
    formats = {"update ms": ".2f", "update_with_bonus ms": ".2f", "solve ms": ".2f", "overhead_measured": ".1%",
               "overhead_solve": ".1%"}  # fmt: skip
    print_table(shown, columns, formats=formats)
    write_json(args.out, dict(args=vars(args), rows=rows))


if __name__ == "__main__":
    main()
