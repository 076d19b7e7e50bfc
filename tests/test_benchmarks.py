"""benchmarks.protocol: the one result schema, the score, the atomic writer, the argument helper, and the committed
grids summarised by their named configurations."""

import json
import math
import pathlib
import re

import numpy as np
import pytest

from benchmarks import compare
from benchmarks.protocol import (
    OPTIONS,
    EvalProtocol,
    RunResult,
    arguments,
    final_score,
    plot_curves,
    save_results,
    seed_statistics,
    write_text,
)

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def test_every_committed_run_file_is_a_run_result():
    """Every stored run of every grid loads in the one schema, its config the grid's protocol (no older schema left)."""
    paths = sorted(RESULTS.glob("*/runs/*.json"))
    assert len(paths) >= 99
    for path in paths:
        run = compare.load_run(path)
        assert path.stem == compare.run_key(run.algo, run.env, run.seed)
        assert set(run.config) == set(compare.protocol(run.config)), path


@pytest.mark.parametrize("config, stored", [("learning", 24), ("pomdp_learning", 4), ("exploration", 6)])
def test_named_configuration_reuses_its_committed_runs(tmp_path, capsys, config, stored):
    """``--config NAME --stored-only`` finds every committed run of the configuration and writes its committed table."""
    import shutil

    committed = RESULTS / config
    out = tmp_path / config
    shutil.copytree(committed / "runs", out / "runs")
    report = compare.main(["--config", config, "--stored-only", "--out", str(out)])
    assert f", {stored} already done" in capsys.readouterr().out
    assert len(report["runs"]) == stored and report["runs"] == json.loads((committed / "compare.json").read_text())["runs"]
    assert (out / "compare.md").read_text().splitlines()[1:] == (committed / "compare.md").read_text().splitlines()[1:]


def test_committed_compare_grid_resumes_and_rewrites_its_summary(tmp_path, capsys):
    """The stored run files are reused as they are (nothing to run, no Ray), and summarise to the stored table."""
    import shutil

    out = tmp_path / "compare"
    shutil.copytree(RESULTS / "compare" / "runs", out / "runs")
    stored = json.loads((RESULTS / "compare" / "compare.json").read_text())
    config = stored["config"]
    argv = ["--algos", *config["algos"], "--envs", *config["envs"], "--seeds", *map(str, config["seeds"]),
            "--steps", str(config["steps"]), "--eval-freq", str(config["eval_freq"]),
            "--eval-episodes", str(config["eval_episodes"]), "--final-evals", str(config["final_evals"]),
            "--epr-config", config["epr_config"], "--out", str(out)]  # fmt: skip
    report = compare.main(argv)
    printed = capsys.readouterr().out
    assert f"{len(stored['runs'])} runs in the grid, {len(stored['runs'])} already done, 0 to run" in printed, printed[:2000]
    assert report["runs"] == stored["runs"]
    summary = json.loads(json.dumps(report["summary"]))  # tuples as JSON lists
    for part in ("scores", "normalisation_bounds", "per_env", "aggregate", "probability_of_improvement"):
        assert summary[part] == stored["summary"][part], part
    table = (out / "compare.md").read_text().splitlines()
    assert table[1:] == (RESULTS / "compare" / "compare.md").read_text().splitlines()[1:]


def test_write_text_is_atomic(tmp_path):
    path = tmp_path / "deep" / "r.json"
    write_text(path, "old")
    with pytest.raises(TypeError):
        write_text(path, None)  # type: ignore[arg-type]  # fails mid-write
    assert path.read_text() == "old" and sorted(p.name for p in path.parent.iterdir()) == ["r.json"]


def test_one_name_per_shared_option():
    """The shared options come from the one helper; no script defines them again (or under a second name)."""
    parser = arguments(None, eval_freq=5, seeds=[0])
    assert parser.parse_args(["--eval-freq", "3", "--seeds", "1", "2"]).eval_freq == 3
    with pytest.raises(SystemExit):
        parser.parse_args(["--eval-every", "3"])
    shared = {"--" + name.replace("_", "-") for name in OPTIONS} | {"--eval-every", "--readme"}
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        defined = set(re.findall(r'add_argument\(\s*"(--[a-z-]+)"', script.read_text()))
        assert not defined & shared, (script.name, defined & shared)


def test_run_result_json_round_trip(tmp_path):
    run = RunResult(
        "epr", "Pendulum-v1", 3, [10, 20], [-1.5, -0.25], wall_s=2.5, config={"steps": 20}, extra={"host": "h"}
    )
    assert RunResult.from_json(json.loads(json.dumps(run.to_json()))) == run
    save_results(tmp_path / "r.json", {"epr@3": run}, [{"run": "epr"}], note="x")
    stored = json.loads((tmp_path / "r.json").read_text())
    assert list(stored) == ["note", "summary", "runs"] and stored["summary"] == [{"run": "epr"}]
    assert {key: RunResult.from_json(record) for key, record in stored["runs"].items()} == {"epr@3": run}
    with pytest.raises(ValueError, match="unknown keys"):
        RunResult.from_json({**run.to_json(), "steps": 20})
    nan = RunResult.from_json(json.loads(json.dumps(RunResult("a", "e", 0, [1], [0.0]).to_json())))
    assert math.isnan(nan.wall_s) and nan.unit == "env steps"


def test_final_score_is_the_mean_of_the_last_four():
    returns = [-100.0, 1.0, 2.0, 3.0, 10.0]
    assert final_score(returns) == pytest.approx(4.0)
    assert RunResult("a", "e", 0, [1, 2, 3, 4, 5], returns).score() == pytest.approx(4.0)
    assert final_score([5.0, 7.0]) == pytest.approx(6.0)  # fewer evaluations: all of them
    stats = seed_statistics([RunResult("a", "e", s, [1, 2, 3, 4, 5], [r + s for r in returns], wall_s=1.0) for s in (0, 2)])
    assert stats["score_mean"] == pytest.approx(5.0) and stats["final_mean"] == pytest.approx(11.0)
    assert stats["final_std"] == pytest.approx(1.0) and stats["best_mean"] == pytest.approx(11.0)


class ConstantPolicy:
    """SB3's ``predict`` with a constant action: a known return on Pendulum-v1 from a known start."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.zeros((len(observation), 1), dtype=np.float32), None


def test_learn_and_evaluate_follows_the_protocol():
    import gymnasium as gym

    learned = []
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    timesteps, means, stds = EvalProtocol(eval_freq=5, eval_episodes=2).learn_and_evaluate(
        learned.append, ConstantPolicy(), env, total=12
    )
    assert learned == [5, 5] and timesteps == [5, 10] and len(means) == len(stds) == 2
    assert all(m < 0 for m in means) and all(s >= 0 for s in stds)


def test_plot_curves_writes_a_png(tmp_path):
    runs = [RunResult("a", "e", s, [1, 2, 3], [0.0, 1.0 + s, 2.0], unit="gradient steps") for s in range(3)]
    path = plot_curves({"panel": {"a": runs, "b": runs[:1]}}, tmp_path / "c.png", reps=50, references={"goal": 1.5})
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_run_records_when_each_evaluation_was_in(tmp_path):
    """compare.run_one, a real tiny rl-zoo3 run: each evaluation's wall time comes from the training Monitor."""
    spec = dict(algo="epr", env="Pendulum-v1", seed=0, steps=300, eval_freq=100, eval_episodes=1,
                epr_config="zoo_configs/epr.yml", threads=1, device="cpu", log_root=str(tmp_path),
                params=["learning_starts:50", "batch_size:32", "n_random_features:16", "embedding_dim:8",
                        "policy_kwargs:dict(net_arch=dict(pi=[16], f=[16], g=[16], qf=[16]))"])  # fmt: skip
    run = compare.run_result(compare.run_one(spec))
    assert run.timesteps == [100, 200, 300]
    times = run.extra["eval_wall_s"]
    # Pendulum's episodes are 200 steps: the evaluations at 100 and 200 ran during the first episode, and the one at
    # 300 after the last finished episode (the run's wall time)
    assert 0.0 < times[0] == times[1] < times[2] == run.wall_s
    stored = compare.load_run(compare.write_json(tmp_path / "run.json", run.to_json()))
    assert stored.extra["eval_wall_s"] == times
