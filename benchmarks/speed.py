"""
Speed benchmark: gradient updates per second of EPR and SB3 SAC, FLOPs of one EPR update at the paper's sizes
against the machine's matmul rate at the same shapes, and replay-buffer bytes per stored step.

    python -m benchmarks.speed                 # prints the tables, writes benchmarks/results/speed.json
    python -m benchmarks.speed --device cuda   # on a GPU

1. Equal widths: EPR and SAC on Pendulum-v1, batch 256, actor (256, 256); SAC's critic (256, 256), EPR's f and g
   (256, 256) with the default d=64, n=256 and W3 width 128. Both are measured in one process, interleaved
   round by round, and the ratio is taken per round (the median is reported).
2. The paper's sizes: f and g (1024, 1024, 1024), n = 1024, critic W3 width 1024, actor (256, 256), batch 256 (and
   d = 256, which the paper does not give). The FLOPs of one update are counted with
   ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, forward and backward). The shapes of every matmul of one
   update are recorded, and the same matmuls are then timed alone: their FLOPs over that time is the machine's
   rate at those shapes. The fraction of that rate that a whole update reaches is counted FLOPs / update time /
   matmul rate. SAC at width 1024 (actor (256, 256), critic (1024, 1024, 1024)) is measured the same way for scale.
3. Buffer bytes per stored step for L = 1 and L = 8, against SB3's ReplayBuffer (Pendulum-v1 and HalfCheetah-v5
   spaces).

EPR is measured with the paper's critic (``benchmarks.protocol.paper_critic``: one f shared by the heads), except
in the whole loop of ``--compile``, which also runs EPR's default critic, three heads with an f each (three copies
of f), and the twin heads with an f each ("per-head f", two copies).

``--compile`` measures ``EPR(compile_update=True)`` instead (writes benchmarks/results/speed_compile.json):
updates/s compiled and eager at the defaults and at the paper's sizes (interleaved round by round, with the
fraction of the matmul rate at the paper's sizes), the compile time (the first compiled train(1) call minus one
eager update) and the break-even number of updates (compile time / time saved per update), and the whole loop
(``learn()``, each algorithm's defaults, Pendulum-v1) of EPR compiled against SB3 SAC eager and SAC with its
networks compiled (``nn.Module.compile``; SB3's train() is not written to be captured whole). The whole loop also
runs EPR's default critic (three heads, an f each), compiled and eager, and the twin heads with an f each, compiled,
next to the paper's critic.
"""

import argparse
import pathlib
import statistics
import sys
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.protocol import arguments, paper_critic, print_table, write_json
from benchmarks.image_buffer_memory import array_bytes  # the buffer's numpy bytes, counted in one place
from sb3_epr import EPR
from sb3_epr.common.buffers import HistoryReplayBuffer

RESULTS = pathlib.Path(__file__).parent / "results"
PAPER_EPR = paper_critic(
    embedding_dim=256,
    n_random_features=1024,
    policy_kwargs=dict(net_arch=dict(pi=[256, 256], f=[1024, 1024, 1024], g=[1024, 1024, 1024], qf=[1024])),
)
PAPER_SAC: dict[str, Any] = dict(policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=[1024, 1024, 1024])))


def filled(model: OffPolicyAlgorithm, steps: int = 600) -> OffPolicyAlgorithm:
    """Fill the buffer with random steps (learning_starts above steps: no update happens)."""
    model.learn(steps)
    return model


def sync(device: str) -> None:
    """Wait for the GPU's queued work (so that it is timed); nothing on a CPU."""
    if device == "cuda":
        th.cuda.synchronize()


def updates_per_second(model: OffPolicyAlgorithm, n_updates: int) -> float:
    sync(model.device.type)
    start = time.perf_counter()
    model.train(n_updates, 256)
    sync(model.device.type)
    return n_updates / (time.perf_counter() - start)


def interleaved(
    first: OffPolicyAlgorithm, second: OffPolicyAlgorithm, rounds: int, n_updates: int
) -> tuple[list[float], list[float]]:
    """Updates/s of two models, measured round by round (the first, then the second, in each round)."""
    first_rates, second_rates = [], []
    for _ in range(rounds):
        first_rates.append(updates_per_second(first, n_updates))
        second_rates.append(updates_per_second(second, n_updates))
    return first_rates, second_rates


def equal_widths(device: str, rounds: int, n_updates: int) -> dict[str, Any]:
    epr = filled(EPR("MlpPolicy", "Pendulum-v1", learning_starts=10_000, seed=0, device=device, **paper_critic()))
    sac = filled(
        SAC("MlpPolicy", "Pendulum-v1", learning_starts=10_000, seed=0, device=device, policy_kwargs=dict(net_arch=[256, 256]))
    )
    epr.train(5, 256)  # warm up
    sac.train(5, 256)
    epr_rates, sac_rates = interleaved(epr, sac, rounds, n_updates)
    ratios = [e / s for e, s in zip(epr_rates, sac_rates, strict=True)]
    return {
        "epr_updates_per_s": statistics.median(epr_rates),
        "sac_updates_per_s": statistics.median(sac_rates),
        "ratio_median": statistics.median(ratios),
        "ratios": ratios,
        "rounds": rounds,
        "updates_per_round": n_updates,
    }


class MatmulRecorder(TorchDispatchMode):
    """Records the operand shapes of every mm/addmm/bmm called inside it."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        name = func.overloadpacket.__name__
        if name in ("mm", "addmm", "bmm"):
            a, b = (args[1], args[2]) if name == "addmm" else (args[0], args[1])
            self.calls.append((name, tuple(a.shape), tuple(b.shape)))
        return func(*args, **(kwargs or {}))


def matmul_rate(calls: list[tuple[str, tuple[int, ...], tuple[int, ...]]], device: str, repeats: int) -> dict[str, float]:
    """Time the same matmuls alone: FLOPs / s at the update's own shapes."""
    operands = [(th.randn(a, device=device), th.randn(b, device=device)) for _, a, b in calls]
    flops = sum(2 * np.prod(a.shape) * b.shape[-1] for a, b in operands)

    def run() -> None:
        for a, b in operands:
            th.matmul(a, b)

    run()
    best = float("inf")
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        run()
        sync(device)
        best = min(best, time.perf_counter() - start)
    return {"matmul_flops": float(flops), "matmul_seconds": best, "matmul_gflops_per_s": flops / best / 1e9}


def paper_sizes(name: str, model: OffPolicyAlgorithm, device: str, n_updates: int, repeats: int) -> dict[str, Any]:
    model.train(2, 256)  # warm up
    counter = FlopCounterMode(display=False)
    with counter:
        model.train(1, 256)
    update_flops = counter.get_total_flops()
    recorder = MatmulRecorder()
    with recorder:
        model.train(1, 256)
    rate = matmul_rate(recorder.calls, device, repeats)
    update_seconds = min(1.0 / updates_per_second(model, n_updates) for _ in range(repeats))
    achieved = update_flops / update_seconds / 1e9
    return {
        "model": name,
        "update_gflop": update_flops / 1e9,
        "update_seconds": update_seconds,
        "achieved_gflops_per_s": achieved,
        **rate,
        "fraction_of_matmul_rate": achieved / rate["matmul_gflops_per_s"],
        "n_matmuls": len(recorder.calls),
    }


def buffer_bytes(env_id: str) -> dict[str, Any]:
    env = gym.make(env_id)
    size = 10_000
    sb3 = array_bytes(ReplayBuffer(size, env.observation_space, env.action_space, "cpu")) / size
    row: dict[str, Any] = {"env": env_id, "sb3_replay_buffer": sb3}
    for length in (1, 8):
        ours = array_bytes(HistoryReplayBuffer(size, env.observation_space, env.action_space, "cpu", history_length=length))
        row[f"history_L{length}"] = ours / size
        row[f"ratio_L{length}"] = ours / size / sb3
    return row


# ---------------------------------------------------------------------- compile_update (python -m benchmarks.speed --compile)
def compile_seconds(model: EPR, eager_update_seconds: float) -> float:
    """Seconds of the first compiled train(1) call (tracing + inductor + one update) minus one eager update."""
    sync(model.device.type)
    start = time.perf_counter()
    model.train(1, 256)
    sync(model.device.type)
    if not model.update_is_compiled:
        raise RuntimeError("compile_update fell back to the eager step: nothing compiled to measure")
    return time.perf_counter() - start - eager_update_seconds


def compiled_updates(device: str, rounds: int, n_updates: int, sizes: dict[str, Any], label: str) -> dict[str, Any]:
    """Updates/s of EPR eager and compiled at the same sizes, interleaved round by round; compile time; break-even."""
    eager = filled(EPR("MlpPolicy", "Pendulum-v1", learning_starts=10_000, seed=0, device=device, **paper_critic(**sizes)))
    compiled = filled(
        EPR("MlpPolicy", "Pendulum-v1", learning_starts=10_000, seed=0, device=device, compile_update=True,
            **paper_critic(**sizes))
    )
    eager.train(2, 256)  # warm up
    eager_update = 1.0 / updates_per_second(eager, 2)
    compile_s = compile_seconds(compiled, eager_update)  # type: ignore[arg-type]
    compiled.train(2, 256)
    eager_rates, compiled_rates = interleaved(eager, compiled, rounds, n_updates)
    ratios = [c / e for c, e in zip(compiled_rates, eager_rates, strict=True)]
    eager_ups, compiled_ups = statistics.median(eager_rates), statistics.median(compiled_rates)
    saved = 1.0 / eager_ups - 1.0 / compiled_ups
    return {
        "sizes": label,
        "eager_updates_per_s": eager_ups,
        "compiled_updates_per_s": compiled_ups,
        "ratio_median": statistics.median(ratios),
        "ratios": ratios,
        "compile_seconds": compile_s,
        "break_even_updates": compile_s / saved if saved > 0 else float("inf"),
        "rounds": rounds,
        "updates_per_round": n_updates,
        "models": (eager, compiled),
    }


def paper_fraction(eager: EPR, compiled: EPR, device: str, n_updates: int, repeats: int) -> dict[str, Any]:
    """The fraction of the matmul rate, eager and compiled: FLOPs counted on the eager update (the same math)."""
    row = paper_sizes("EPR eager (paper sizes)", eager, device, n_updates, repeats)
    compiled_seconds = min(1.0 / updates_per_second(compiled, n_updates) for _ in range(repeats))
    achieved = row["update_gflop"] / compiled_seconds
    return {
        "eager": row,
        "compiled_update_seconds": compiled_seconds,
        "compiled_achieved_gflops_per_s": achieved,
        "compiled_fraction_of_matmul_rate": achieved / row["matmul_gflops_per_s"],
    }


def _compile_sac_networks(sac: SAC) -> SAC:
    """SAC with its networks compiled (``nn.Module.compile``); SB3's train() itself stays eager."""
    modules: tuple[th.nn.Module, ...] = (sac.actor.latent_pi, sac.actor.mu, sac.actor.log_std, sac.critic, sac.critic_target)  # type: ignore[assignment]
    for module in modules:
        module.compile()
    return sac


def whole_loop(device: str, rounds: int, steps: int, with_sac_compiled: bool) -> dict[str, Any]:
    """
    Env steps/s of ``learn()`` at each algorithm's defaults on Pendulum-v1, after the warm-up (and the compile),
    interleaved round by round, every model at one update per env step (SAC's default; EPR's default of two
    updates per env step costs about twice the update time, so EPR runs here with ``gradient_steps=1``). EPR runs
    with the paper's critic (``epr_*``), with its default critic, three heads with an f each
    (``epr_three_heads_*``), and with twin heads with an f each (``epr_per_head_twin_compiled``).
    """
    one: dict[str, Any] = dict(seed=0, device=device, gradient_steps=1)
    models: dict[str, OffPolicyAlgorithm] = {
        "epr_compiled": EPR("MlpPolicy", "Pendulum-v1", compile_update=True, **one, **paper_critic()),
        "epr_eager": EPR("MlpPolicy", "Pendulum-v1", **one, **paper_critic()),
        "epr_three_heads_compiled": EPR("MlpPolicy", "Pendulum-v1", compile_update=True, **one),
        "epr_three_heads_eager": EPR("MlpPolicy", "Pendulum-v1", **one),
        "epr_per_head_twin_compiled": EPR(
            "MlpPolicy", "Pendulum-v1", compile_update=True, policy_kwargs=dict(n_critics=2), **one
        ),
        "sac_eager": SAC("MlpPolicy", "Pendulum-v1", seed=0, device=device),
    }
    if with_sac_compiled:
        models["sac_compiled_networks"] = _compile_sac_networks(SAC("MlpPolicy", "Pendulum-v1", seed=0, device=device))
    warm_up: dict[str, float] = {}
    for name, model in models.items():  # past learning_starts, so that the first updates (and compiles) are done
        start = time.perf_counter()
        model.learn(model.learning_starts + 20)
        warm_up[name] = time.perf_counter() - start
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(rounds):
        for name, model in models.items():
            start = time.perf_counter()
            model.learn(steps, reset_num_timesteps=False)
            rates[name].append(steps / (time.perf_counter() - start))
    result: dict[str, Any] = {
        "steps_per_round": steps,
        "rounds": rounds,
        "warm_up_seconds": warm_up,
        "steps_per_s": {name: statistics.median(values) for name, values in rates.items()},
        "steps_per_s_rounds": rates,
    }
    for compiled in ("epr_compiled", "epr_three_heads_compiled", "epr_per_head_twin_compiled"):
        for other in [name for name in models if name != compiled]:
            per_round = [c / o for c, o in zip(rates[compiled], rates[other], strict=True)]
            result[f"{compiled}_over_{other}"] = statistics.median(per_round)
            result[f"{compiled}_over_{other}_rounds"] = per_round
    return result


def compile_main(args: argparse.Namespace) -> None:
    """The compile_update measurements; writes ``args.compile_out``."""
    import os
    import platform

    result: dict[str, Any] = {
        "device": args.device,
        "torch_threads": th.get_num_threads(),
        "torch": th.__version__,
        "cpu": platform.processor() or platform.machine(),
        "load_average_at_start": os.getloadavg(),
        # A fresh directory here means every compile time below is a cold compile (no inductor cache)
        "inductor_cache_dir": os.environ.get("TORCHINDUCTOR_CACHE_DIR", "default (may be warm)"),
        "command": " ".join(sys.argv),
    }
    if not args.skip_updates:
        equal = compiled_updates(args.device, args.rounds, args.updates, {}, "defaults (f, g 256x2, d=64, n=256)")
        equal.pop("models")
        result["updates_equal_widths"] = equal
        print(f"\nEPR updates/s at the defaults: eager {equal['eager_updates_per_s']:.1f}, compiled "
              f"{equal['compiled_updates_per_s']:.1f}, ratio {equal['ratio_median']:.3f} "
              f"{[round(r, 3) for r in equal['ratios']]}")
        print(f"compile {equal['compile_seconds']:.1f} s, break-even {equal['break_even_updates']:.0f} updates", flush=True)
    if not args.skip_paper:
        paper = compiled_updates(args.device, args.repeats, args.paper_updates, PAPER_EPR, "paper (f, g 1024x3, n=1024)")
        eager, compiled = paper.pop("models")
        paper["fraction"] = paper_fraction(eager, compiled, args.device, args.paper_updates, args.repeats)
        del eager, compiled
        result["updates_paper_sizes"] = paper
        fraction = paper["fraction"]
        print(f"\nEPR updates/s at the paper's sizes: eager {paper['eager_updates_per_s']:.2f}, compiled "
              f"{paper['compiled_updates_per_s']:.2f}, ratio {paper['ratio_median']:.3f}; fraction of the matmul rate "
              f"eager {fraction['eager']['fraction_of_matmul_rate']:.2f}, compiled "
              f"{fraction['compiled_fraction_of_matmul_rate']:.2f}")
        print(f"compile {paper['compile_seconds']:.1f} s, break-even {paper['break_even_updates']:.0f} updates", flush=True)
    if not args.skip_loop:
        loop = whole_loop(args.device, args.rounds, args.loop_steps, not args.skip_sac_compiled)
        result["whole_loop_defaults"] = loop
        rates = {k: round(v, 1) for k, v in loop["steps_per_s"].items()}
        print("\nWhole loop (learn(), defaults, Pendulum-v1), env steps/s:", rates)
        print({k: round(v, 3) for k, v in loop.items() if "_compiled_over_" in k and not k.endswith("rounds")})
    result["load_average_at_end"] = os.getloadavg()
    write_json(args.compile_out, result)
    print(f"\nwrote {args.compile_out}")


def main() -> None:
    parser = arguments(__doc__, device="cpu", threads=1, out=RESULTS / "speed.json")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=100, help="updates per round at equal widths")
    parser.add_argument("--paper-updates", type=int, default=5, help="updates per timing at the paper's sizes")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-paper", action="store_true")
    parser.add_argument("--compile", action="store_true", help="only the compile_update measurements")
    parser.add_argument("--skip-updates", action="store_true", help="with --compile: no updates/s at the defaults")
    parser.add_argument("--skip-loop", action="store_true", help="with --compile: no whole-loop measurement")
    parser.add_argument("--skip-sac-compiled", action="store_true", help="with --compile: no SAC with compiled networks")
    parser.add_argument("--loop-steps", type=int, default=300, help="with --compile: env steps per whole-loop round")
    parser.add_argument("--compile-out", type=pathlib.Path, default=RESULTS / "speed_compile.json")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    if args.compile:
        compile_main(args)
        return

    result: dict[str, Any] = {"device": args.device, "torch_threads": th.get_num_threads(), "torch": th.__version__}
    result["equal_widths"] = equal_widths(args.device, args.rounds, args.updates)
    eq = result["equal_widths"]
    rates = [{"algorithm": name, "updates/s": eq[f"{name.lower()}_updates_per_s"]} for name in ("EPR", "SAC")]
    print_table(rates, ["algorithm", "updates/s"], f"Equal widths (Pendulum-v1, batch 256, {th.get_num_threads()} threads)")
    print(f"EPR / SAC per round: {[round(r, 3) for r in eq['ratios']]}, median {eq['ratio_median']:.3f}")

    if not args.skip_paper:
        rows = []
        epr = filled(EPR("MlpPolicy", "Pendulum-v1", learning_starts=10_000, seed=0, device=args.device, **PAPER_EPR))
        rows.append(paper_sizes("EPR (paper sizes)", epr, args.device, args.paper_updates, args.repeats))
        del epr
        sac = filled(SAC("MlpPolicy", "Pendulum-v1", learning_starts=10_000, seed=0, device=args.device, **PAPER_SAC))
        rows.append(paper_sizes("SAC (critic 1024x3)", sac, args.device, args.paper_updates, args.repeats))
        result["paper_sizes"] = rows
        columns = ["model", "update_gflop", "update_seconds", "achieved_gflops_per_s", "matmul_gflops_per_s"]
        formats = {"update_gflop": ".2f", "update_seconds": ".3f", "fraction_of_matmul_rate": ".2f"}
        title = "Paper sizes: FLOPs of one update against the matmul rate at the same shapes"
        print_table(rows, [*columns, "fraction_of_matmul_rate"], title, formats)

    result["buffer_bytes_per_step"] = [buffer_bytes("Pendulum-v1"), buffer_bytes("HalfCheetah-v5")]
    columns = ["env", "sb3_replay_buffer", "history_L1", "history_L8", "ratio_L8"]
    print_table(result["buffer_bytes_per_step"], columns, "Replay buffer bytes per stored step", {"ratio_L8": ".3f"})
    write_json(args.out, result)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
