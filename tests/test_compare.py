"""benchmarks.compare: the grid on a real local Ray instance, resuming, and the rliable summary."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from benchmarks import compare
from benchmarks.protocol import RunResult, final_score, improvement_intervals, improvement_probability, iqm

ROOT = pathlib.Path(__file__).resolve().parent.parent

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Ray waits a fixed 30 s for its raylet to register; on a loaded machine that start can time out. The grid itself is
# not at fault then, and no run has started: start it again, a few times.
RAY_START_TIMED_OUT = "timed out during startup"
RAY_START_TRIES = 4


def run_grid(command: list[str], cwd: pathlib.Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    """Run a grid command; retry it when only the local Ray instance's start timed out."""
    for _ in range(RAY_START_TRIES):
        result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, env=env, timeout=timeout)
        if result.returncode == 0 or RAY_START_TIMED_OUT not in result.stdout + result.stderr:
            return result
    return result


def test_grid_skips_mdp_envs_for_pomdp_only_algos():
    runs = compare.grid(list(compare.ALGOS), ["Pendulum-v1", "PendulumNoVel-v1", "DMC-walker-run-pomdp-v0"], [0, 1])
    assert ("sac_history", "Pendulum-v1", 0) not in runs and ("recurrent_ppo", "Pendulum-v1", 1) not in runs
    assert ("recurrent_ppo", "PendulumNoVel-v1", 1) in runs and ("sac_history", "DMC-walker-run-pomdp-v0", 0) in runs
    assert len(runs) == 2 * (8 + 14 + 14)
    # every algorithm's config is a real file, and every run's arguments name it with the same eval protocol
    spec = dict(algo="tqc", env="Pendulum-v1", seed=3, steps=10, eval_freq=5, eval_episodes=2, epr_config="x.yml")
    arguments = compare.zoo_arguments({**spec, "threads": 1, "device": "cpu"}, "logs")
    assert arguments[arguments.index("--conf-file") + 1] == str(compare.ALGOS["tqc"].config)
    assert arguments[arguments.index("--eval-freq") + 1] == "5" and arguments[arguments.index("--eval-episodes") + 1] == "2"
    assert all(spec.config.is_file() for spec in compare.ALGOS.values())


def fake_run(algo: str, env_id: str, seed: int, curve: list[float]) -> RunResult:
    return RunResult(algo, env_id, seed, timesteps=[100 * (i + 1) for i in range(len(curve))], mean_returns=curve)


def test_summary_iqm_and_probability_of_improvement():
    seeds = [0, 1, 2, 3]
    results = {}
    for seed in seeds:
        for env_id, offset in (("A-v0", 0.0), ("B-v0", 100.0)):
            epr = fake_run("epr", env_id, seed, [0.0, offset + 10.0 + seed])
            sac = fake_run("sac", env_id, seed, [0.0, offset + seed - 10.0])
            results[compare.run_key("epr", env_id, seed)] = epr
            results[compare.run_key("sac", env_id, seed)] = sac
    summary = compare.summarize(results, ["epr", "sac"], ["A-v0", "B-v0"], seeds, final_evals=1, reps=200)
    # IQM of 10, 11, 12, 13 is the mean of the middle two
    assert summary["per_env"]["A-v0"]["EPR"]["iqm"] == pytest.approx(11.5)
    low, high = summary["per_env"]["A-v0"]["EPR"]["ci"]
    assert 10.0 <= low <= 11.5 <= high <= 13.0
    # EPR beats SAC on every seed of every env
    assert summary["probability_of_improvement"]["EPR,SAC"]["value"] == pytest.approx(1.0)
    assert summary["aggregate"]["EPR"]["iqm"]["value"] > summary["aggregate"]["SAC"]["iqm"]["value"]
    assert summary["aggregate"]["EPR"]["n_envs"] == 2
    # a run's score averages its last evaluations
    assert final_score(fake_run("epr", "A-v0", 0, [1.0, 2.0, 4.0]).mean_returns, 2) == pytest.approx(3.0)


def test_numpy_statistics_match_rliable():
    """The statistics that the bootstrap evaluates are rliable's, only vectorised."""
    from rliable import metrics

    rng = np.random.default_rng(0)
    for runs, tasks in ((1, 1), (2, 1), (3, 1), (4, 2), (5, 3), (7, 1), (10, 4)):
        scores = rng.normal(size=(runs, tasks))
        assert iqm(scores) == pytest.approx(metrics.aggregate_iqm(scores))
        x = rng.integers(0, 3, size=(runs, tasks)).astype(float)  # ties included
        y = rng.integers(0, 3, size=(runs + 1, tasks)).astype(float)
        assert improvement_probability(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
        assert improvement_probability(x, x) == pytest.approx(0.5)
    curves = rng.normal(size=(5, 1, 11))  # (runs, tasks, evaluations): the IQM at every evaluation in one call
    expected = [metrics.aggregate_iqm(curves[..., t]) for t in range(11)]
    np.testing.assert_allclose(iqm(curves.reshape(-1, 11), axis=0), expected)


def test_improvement_intervals_use_the_seeds_each_side_has_on_every_shared_env():
    """While a grid lands, a seed missing on one env is left out of P on both envs, for either side of a pair."""
    scores = {
        "EPR": {"A": {0: 5.0, 1: 5.0, 2: -5.0}, "B": {0: 5.0, 1: 5.0}},  # seed 2 has not landed on B
        "SAC": {"A": {0: 0.0, 3: 0.0}, "B": {0: 0.0, 3: 0.0}, "C": {0: 9.0}},  # C is not EPR's: not compared there
        "Peer": {"C": {0: 1.0}},  # shares no env with EPR
    }
    result = improvement_intervals(scores, "EPR", ["A", "B", "C"], reps=50)
    assert set(result) == {"SAC"}
    assert result["SAC"]["seeds"] == {"EPR": [0, 1], "SAC": [0, 3]}
    # seeds 0 and 1 of EPR beat every SAC seed on both envs; with seed 2 on env A it would be below 1
    assert result["SAC"]["value"] == pytest.approx(improvement_probability(np.full((2, 2), 5.0), np.zeros((2, 2))))
    assert result["SAC"]["value"] == pytest.approx(1.0)


def test_docs_page_blocks_are_replaced_one_at_a_time(tmp_path):
    """A page holds several grids' tables; --docs-block picks which one a run rewrites."""
    page = tmp_path / "page.md"
    novel, mdp = compare.block_markers("novel"), compare.block_markers("mdp")
    page.write_text(f"top\n{novel[0]}\nold novel\n{novel[1]}\nmiddle\n{mdp[0]}\nold mdp\n{mdp[1]}\nend\n")
    compare.update_readme(page, "new mdp table\n", "mdp")
    text = page.read_text()
    assert "old novel" in text and "old mdp" not in text
    assert f"{mdp[0]}\nnew mdp table\n{mdp[1]}\nend\n" in text
    with pytest.raises(ValueError, match="compare_epr_gru:start"):
        compare.update_readme(page, "x", "compare_epr_gru")
    assert page.read_text() == text  # nothing written when the block is missing


@pytest.mark.slow
def test_two_run_grid_on_local_ray(tmp_path):
    readme = tmp_path / "README.md"
    start, end = compare.block_markers("compare")
    readme.write_text(f"# title\n\n{start}\nold\n{end}\n\nafter\n")
    out = tmp_path / "grid"
    command = [
        sys.executable, "-m", "benchmarks.compare", "--algos", "epr", "sac", "--envs", "Pendulum-v1",
        "--seeds", "0", "--steps", "200", "--eval-freq", "100", "--eval-episodes", "1", "--final-evals", "1",
        "--params", "learning_starts:50", "batch_size:32", "--num-cpus", "2", "--reps", "100", "--out", str(out),
        "--docs-page", str(readme),
    ]  # fmt: skip
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}  # a local instance
    env["OMP_NUM_THREADS"] = "1"
    env["RAY_USAGE_STATS_ENABLED"] = "0"  # no usage report at start-up
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])  # run from tmp_path
    first = run_grid(command, tmp_path, env, timeout=1200)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert "2 runs in the grid, 0 already done, 2 to run" in first.stdout
    assert "Started a local Ray instance" in first.stdout + first.stderr

    report = json.loads((out / "compare.json").read_text())
    assert set(report["runs"]) == {"epr__Pendulum-v1__0", "sac__Pendulum-v1__0"}
    for key, record in report["runs"].items():
        run = RunResult.from_json(record)  # one schema: the RunResult record
        assert run.timesteps == [100, 200] and len(run.mean_returns) == 2
        assert all(np.isfinite(run.mean_returns)) and run.wall_s > 0 and run.unit == "env steps"
        assert run.config["steps"] == 200 and run.config["params"] == ["learning_starts:50", "batch_size:32"]
        assert run.extra["host"] and RunResult.from_json(json.loads((out / "runs" / f"{key}.json").read_text())) == run
    table = (out / "compare.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| EPR |") or line.startswith("| SAC |")]
    assert len(rows) == 2 and "Pendulum-v1" in table
    epr_iqm = report["summary"]["per_env"]["Pendulum-v1"]["EPR"]["iqm"]
    assert f"{epr_iqm:.1f}" in rows[0]
    # one seed each: P(EPR > SAC) is 1, 0 or 1/2 as EPR's score (its last evaluation) is above, below or equal
    epr_score = report["runs"]["epr__Pendulum-v1__0"]["mean_returns"][-1]
    sac_score = report["runs"]["sac__Pendulum-v1__0"]["mean_returns"][-1]
    expected = 0.5 if epr_score == sac_score else float(epr_score > sac_score)
    assert report["summary"]["probability_of_improvement"]["EPR,SAC"]["value"] == pytest.approx(expected)
    for name in ("learning_curves.png", "aggregate.png", "probability_of_improvement.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 2000, name
    text = readme.read_text()
    assert "old" not in text and rows[0] in text and text.endswith(f"{end}\n\nafter\n")

    # resume: nothing is recomputed, the stored runs are reused as they are
    stored = {p.name: p.read_text() for p in (out / "runs").glob("*.json")}
    second = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=600)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "2 runs in the grid, 2 already done, 0 to run" in second.stdout
    assert "Started a local Ray instance" not in second.stdout + second.stderr
    assert {p.name: p.read_text() for p in (out / "runs").glob("*.json")} == stored

    # --stored-only: a grid that is not finished (seed 1 never ran) is summarised from its stored runs, nothing runs
    at = command.index("--seeds")
    partial = [*command[:at], "--seeds", "0", "1", *command[at + 2 :]]
    third = subprocess.run([*partial, "--stored-only"], cwd=tmp_path, capture_output=True, text=True, env=env, timeout=600)
    assert third.returncode == 0, third.stderr[-3000:]
    assert "4 runs in the grid, 2 already done, 2 to run" in third.stdout and "not running the 2 missing runs" in third.stdout
    assert "Started a local Ray instance" not in third.stdout + third.stderr
    assert {p.name: p.read_text() for p in (out / "runs").glob("*.json")} == stored
    partial_table = (out / "compare.md").read_text()
    assert "Unfinished grid: 2 of its 4 runs are stored" in partial_table
    assert "| EPR | — |" in partial_table and "| SAC | — |" in partial_table  # no cell has both seeds


def test_named_configuration_and_its_overrides():
    """--config NAME sets the grid's settings; options given with it win; an algorithm's own params come first."""
    args = compare.parse_args(["--config", "pomdp_learning", "--seeds", "0"])
    assert args.seeds == [0] and args.envs == ["HopperNoVel-v5"] and args.params == ["learning_starts:5000"]
    assert args.out == compare.RESULTS / "pomdp_learning"
    assert compare.parse_args([]).envs == ["Pendulum-v1", "PendulumNoVel-v1"]  # no configuration: the defaults
    params = ["critic_trains_encoder:False", "batch_size:8"]
    spec = dict(algo="epr_detached", env="Pendulum-v1", seed=0, steps=10, eval_freq=5, eval_episodes=1,
                epr_config="e.yml", params=params, threads=1, device="cpu")  # fmt: skip
    arguments = compare.zoo_arguments(spec, "logs")
    assert arguments[arguments.index("--conf-file") + 1] == "e.yml"  # EPR's ablations follow --epr-config
    assert arguments[-3:] == ["-params", "critic_trains_encoder:False", "batch_size:8"]
