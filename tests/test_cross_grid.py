"""benchmarks.cross_grid: rows from several grids' run files in one table, and its refusals."""

import json
import math
import pathlib
import shlex

import numpy as np
import pytest

from benchmarks import cross_grid
from benchmarks.protocol import RunResult

ROOT = pathlib.Path(__file__).resolve().parent.parent
STORED = ROOT / "benchmarks" / "results" / "compare_novel"


def write_run(folder: pathlib.Path, algo: str, seed: int, curve: list[float], steps: int = 200, env: str = "A-v0",
              params: list[str] | None = None) -> None:
    config = {"algo": algo, "env": env, "seed": seed, "steps": steps, "eval_freq": 100, "eval_episodes": 2,
              "params": params or []}
    run = RunResult(algo, env, seed, timesteps=[100 * (i + 1) for i in range(len(curve))], mean_returns=curve,
                    wall_s=10.0, config=config)
    (folder / "runs").mkdir(parents=True, exist_ok=True)
    (folder / "runs" / f"{algo}__{env}__{seed}.json").write_text(json.dumps(run.to_json()))


def test_rows_from_two_grids(tmp_path):
    for seed in range(4):
        write_run(tmp_path / "grid_a", "epr", seed, [0.0, 10.0 + seed])  # scores 10..13
        write_run(tmp_path / "grid_b", "sac", seed, [0.0, seed - 10.0])  # scores -10..-7
        write_run(tmp_path / "grid_c", "epr", seed, [0.0, (10.0 + seed) / 2])  # scores 5..6.5
    report = cross_grid.main([
        "--row", "EPR long", str(tmp_path / "grid_a" / "runs" / "*.json"),
        "--row", "SAC", str(tmp_path / "grid_b" / "runs" / "*.json"),
        "--row", "EPR half", str(tmp_path / "grid_c" / "runs" / "*.json"),
        "--final-evals", "1", "--reps", "200", "--out", str(tmp_path / "out"),
    ])
    summary = report["summary"]
    assert summary["per_env"]["A-v0"]["EPR long"]["iqm"] == pytest.approx(11.5)  # the middle two of 10..13
    assert summary["per_env"]["A-v0"]["SAC"]["seeds"] == [0, 1, 2, 3]
    assert summary["probability_of_improvement"]["SAC"]["value"] == pytest.approx(1.0)  # every seed above
    assert summary["iqm_ratio"]["EPR half"]["A-v0"] == pytest.approx(2.0)
    assert summary["iqm_ratio"]["SAC"]["A-v0"] is None  # no ratio against a negative return
    assert summary["steps_per_second"]["SAC"] == pytest.approx(20.0)  # 200 steps in 10 s per run
    table = (tmp_path / "out" / "cross_grid.md").read_text()
    assert "| EPR long | 11.5 [" in table and "P(EPR long > row)" in table and "| 2.00x |" in table
    assert "n/a (IQM ≤ 0)" in table
    # the header's command, pasted into a shell, gives back the same arguments (labels with spaces, globs)
    pasted = table.split("python -m benchmarks.cross_grid ", 1)[1].split("`", 1)[0]
    assert shlex.split(pasted)[:2] == ["--row", "EPR long"] and shlex.split(pasted)[2].endswith("*.json")
    assert json.loads((tmp_path / "out" / "cross_grid.json").read_text())["summary"]["first"] == "EPR long"


def test_row_from_several_globs(tmp_path):
    """One row's seeds from two grids' folders: every matched run counts, and a glob that matches nothing refuses."""
    for seed in range(2):
        write_run(tmp_path / "first", "epr", seed, [0.0, 10.0 * (seed + 1)])  # scores 10, 20
    write_run(tmp_path / "later", "epr", 2, [0.0, 60.0])  # score 60
    for seed in range(3):
        write_run(tmp_path / "base", "sac", seed, [0.0, 1.0])
    report = cross_grid.main([
        "--row", "EPR", str(tmp_path / "first" / "runs" / "*.json"), str(tmp_path / "later" / "runs" / "*.json"),
        "--row", "SAC", str(tmp_path / "base" / "runs" / "*.json"),
        "--final-evals", "1", "--reps", "100", "--out", str(tmp_path / "out"),
    ])
    epr = report["summary"]["per_env"]["A-v0"]["EPR"]
    assert epr["seeds"] == [0, 1, 2] and epr["iqm"] == pytest.approx(30.0)  # fewer than four seeds: their mean
    assert report["rows"]["EPR"] == [str(tmp_path / "first" / "runs" / "*.json"), str(tmp_path / "later" / "runs" / "*.json")]
    with pytest.raises(ValueError, match="no run file matches"):
        cross_grid.load_row("EPR", str(tmp_path / "first" / "runs" / "*.json"), str(tmp_path / "none" / "*.json"))
    with pytest.raises(ValueError, match="two runs of A-v0 with seed 0"):  # the same folder twice
        cross_grid.load_row("EPR", str(tmp_path / "first" / "runs" / "*.json"), str(tmp_path / "first" / "runs" / "*.json"))
    with pytest.raises(ValueError, match="needs a label and at least one glob"):
        cross_grid.main(["--row", "EPR", "--row", "SAC", str(tmp_path / "base" / "runs" / "*.json"),
                         "--out", str(tmp_path / "out2")])
    assert not (tmp_path / "out2").exists()


def test_stored_grid_row_matches_compare_summary(tmp_path):
    """Read from a real stored grid, a row's IQM is the one benchmarks.compare wrote for that grid."""
    stored = json.loads((STORED / "compare.json").read_text())["summary"]["per_env"]["HalfCheetahNoVel-v5"]
    runs = cross_grid.load_row("EPR", str(STORED / "runs" / "epr__HalfCheetahNoVel-v5__*.json"))
    summary = cross_grid.summarize({"EPR": runs}, reps=100)
    assert summary["per_env"]["HalfCheetahNoVel-v5"]["EPR"]["iqm"] == pytest.approx(stored["EPR"]["iqm"])
    assert np.isfinite(summary["steps_per_second"]["EPR"])


def test_refusals(tmp_path):
    with pytest.raises(ValueError, match="no run file matches"):
        cross_grid.load_row("empty", str(tmp_path / "nothing" / "*.json"))
    write_run(tmp_path / "a", "epr", 0, [1.0, 2.0], steps=200)
    write_run(tmp_path / "b", "epr", 0, [1.0, 2.0], steps=400)
    rows = {
        "short": cross_grid.load_row("short", str(tmp_path / "a" / "runs" / "*.json")),
        "long": cross_grid.load_row("long", str(tmp_path / "b" / "runs" / "*.json")),
    }
    with pytest.raises(ValueError, match=r"steps=400.*steps=200"):
        cross_grid.summarize(rows)
    with pytest.raises(ValueError, match="labels must differ"):
        cross_grid.main(["--row", "x", str(tmp_path / "a" / "runs" / "*.json"), "--row", "x",
                         str(tmp_path / "a" / "runs" / "*.json"), "--out", str(tmp_path / "out")])
    # the same (env, seed) twice in one row
    write_run(tmp_path / "c", "epr", 0, [1.0, 2.0])
    write_run(tmp_path / "c", "sac", 0, [1.0, 2.0])
    with pytest.raises(ValueError, match="two runs of A-v0 with seed 0"):
        cross_grid.load_row("mixed", str(tmp_path / "c" / "runs" / "*.json"))
    assert not (tmp_path / "out").exists()  # nothing written for a refused command


def test_wall_time_to_each_rows_score(tmp_path):
    """The first row's time to another row's final IQM, from its runs' evaluation wall times."""
    curves = {0: [0.0, 5.0, 20.0, 30.0], 1: [0.0, 30.0, 30.0, 30.0], 2: [0.0, 0.0, 0.0, 0.0]}
    for seed, curve in curves.items():
        write_run(tmp_path / "epr", "epr", seed, curve, steps=400)
        path = tmp_path / "epr" / "runs" / f"epr__A-v0__{seed}.json"
        record = json.loads(path.read_text())
        record["extra"]["eval_wall_s"] = [1.0, 2.0, 3.0, 4.0]
        path.write_text(json.dumps(record))
        write_run(tmp_path / "sac", "sac", seed, [12.0, 12.0, 12.0, 12.0], steps=400)  # final IQM 12
    report = cross_grid.main(["--row", "EPR", str(tmp_path / "epr" / "runs" / "*.json"),
                              "--row", "SAC", str(tmp_path / "sac" / "runs" / "*.json"),
                              "--final-evals", "2", "--reps", "100", "--out", str(tmp_path / "out")])
    cell = report["summary"]["time_to_score"]["SAC"]["A-v0"]
    # trailing means over 2 evaluations: seed 0 reaches 12 at the third (12.5), seed 1 at the second, seed 2 never
    assert cell["times"] == [3.0, 2.0, math.inf] and cell["median"] == 3.0 and cell["reached"] == 2
    assert cell["row_wall_s"] == 10.0
    table = (tmp_path / "out" / "cross_grid.md").read_text()
    assert "| SAC | A-v0 | 12.0 | 3 | 2 of 3 | 10 | 0.30 |" in table
    assert (tmp_path / "out" / "learning_curves.png").stat().st_size > 0
    # runs without evaluation wall times (older run files): no time table
    older = cross_grid.summarize({"SAC": cross_grid.load_row("SAC", str(tmp_path / "sac" / "runs" / "*.json")),
                                  "EPR": cross_grid.load_row("EPR", str(tmp_path / "epr" / "runs" / "*.json"))})
    assert older["time_to_score"] == {}


def test_grid_still_landing(tmp_path):
    """Seeds missing on one env: the IQM cells use every landed seed; P uses the seeds the row has on every env."""
    for seed in range(4):
        write_run(tmp_path / "epr", "epr", seed, [0.0, 100.0 if seed < 2 else -100.0], env="A-v0")
        write_run(tmp_path / "sac", "sac", seed, [0.0, 0.0], env="A-v0")
        write_run(tmp_path / "sac", "sac", seed, [0.0, 0.0], env="B-v0")
    for seed in range(2):  # env B: only seeds 0 and 1 of the first row have landed
        write_run(tmp_path / "epr", "epr", seed, [0.0, 100.0], env="B-v0")
    report = cross_grid.main(["--row", "EPR", str(tmp_path / "epr" / "runs" / "*.json"),
                              "--row", "SAC", str(tmp_path / "sac" / "runs" / "*.json"),
                              "--final-evals", "1", "--reps", "100", "--out", str(tmp_path / "out")])
    summary = report["summary"]
    assert summary["per_env"]["A-v0"]["EPR"]["seeds"] == [0, 1, 2, 3]
    assert summary["probability_of_improvement"]["SAC"]["seeds"] == {"EPR": [0, 1], "SAC": [0, 1, 2, 3]}
    # with seeds 2 and 3 of env A (below every SAC seed) it would be 0.75; seeds 0 and 1 beat every SAC seed
    assert summary["probability_of_improvement"]["SAC"]["value"] == pytest.approx(1.0)
    table = (tmp_path / "out" / "cross_grid.md").read_text()
    assert "| A-v0: 0, 1, 2, 3; B-v0: 0, 1 |" in table and "(EPR: 0, 1)" in table
    assert "| 0, 1, 2, 3 |" in table  # a row with every seed on every env lists them once
