"""benchmarks.protocol: the one result schema, the score, and the committed results summarised by the shared code."""

import json
import math
import pathlib

import numpy as np
import pytest

from benchmarks import compare, convert_results, exploration, offline
from benchmarks.protocol import (
    EvalProtocol,
    RunResult,
    final_score,
    group_runs,
    load_results,
    plot_curves,
    save_results,
    seed_statistics,
)

RESULTS = pathlib.Path(__file__).resolve().parent.parent / "benchmarks" / "results"
SUMMARY_KEYS = ("final_mean", "final_std", "best_mean", "mean_over_evals", "wall_s_mean")


def assert_rows_recomputed(stored: list[dict], recomputed: list[dict], name: str) -> None:
    """Every number of every stored summary row is the one the shared code recomputes from the runs."""
    assert [row[name] for row in stored] == [row[name] for row in recomputed]
    for old, new in zip(stored, recomputed, strict=True):
        checked = [key for key in old if isinstance(old[key], float)]
        assert checked, old
        for key in checked:
            assert new[key] == pytest.approx(old[key], rel=1e-12), (old[name], key)
        assert new["seeds"] == old["seeds"]


@pytest.mark.parametrize("name", ["learning_pendulum", "learning_novel", "learning"])
def test_committed_learning_results_summarise_to_their_numbers(name):
    runs, summary = load_results(RESULTS / f"{name}.json")
    groups = group_runs(runs.values())
    recomputed = [{"run": row["run"], **seed_statistics(groups[row["run"]])} for row in summary]
    assert_rows_recomputed(summary, recomputed, "run")
    config = {"steps": 20_000, "eval_freq": 2_000, "eval_episodes": 5}
    assert all(r.unit == "env steps" and r.config == config for r in runs.values())
    if name == "learning_pendulum":  # the README's table: EPR (default) -130.3 +- 29.3 at 20k, SAC -130.5 +- 29.5
        rows = {row["run"]: row for row in recomputed}
        assert round(rows["pendulum/epr_joint"]["final_mean"], 1) == -130.3
        assert round(rows["pendulum/epr_joint"]["final_std"], 1) == 29.3
        assert round(rows["pendulum/sac"]["final_mean"], 1) == -130.5
        assert [len(r.mean_returns) for r in groups["pendulum/sac"]] == [10, 10, 10]


def test_committed_pomdp_results_summarise_to_their_numbers():
    for name in ("pomdp_learning", "pomdp_learning_sac"):
        from benchmarks import pomdp_learning

        runs, summary = load_results(RESULTS / f"{name}.json")
        assert_rows_recomputed(summary, pomdp_learning.summarize(runs), "run")


def test_committed_exploration_and_offline_results():
    runs, summary = load_results(RESULTS / "exploration.json")
    assert summary == exploration.summarize(runs, goal=90.0)
    # the README: the goal (eval return > 90) in 3 of 3 seeds with beta = 5, 0 of 3 without
    assert [(row["setting"], row["reached_goal"], row["seeds"]) for row in summary] == [("beta=5", 3, 3), ("beta=0", 0, 3)]
    assert [round(r.mean_returns[-1], 1) for r in group_runs(runs.values())["beta=5"]] == [94.8, 94.8, 95.0]

    path = RESULTS / "offline.json"
    runs, summary = load_results(path)
    header = json.loads(path.read_text())
    assert summary == offline.summarize(runs, header["behaviour"], header.get("behaviour_cloning", []))
    assert all(r.unit == "gradient steps" and r.timesteps == [2000, 4000, 6000] for r in runs.values())
    # the README's table: final eval return, mean +- std over 3 seeds
    table = {row["policy"]: (round(row["final_mean"], 1), round(row["final_std"], 1)) for row in summary}
    assert table == {
        "behaviour (SAC)": (-912.7, 191.6),
        "EPR, no pessimism": (-411.9, 179.4),
        "EPR-LCB, beta=1": (-487.5, 262.5),
        "EPR-LCB, beta=5": (-646.3, 164.0),
    }


def test_committed_compare_results_resume_and_summarise():
    stored = json.loads((RESULTS / "compare" / "compare.json").read_text())
    for path in sorted((RESULTS / "compare" / "runs").glob("*.json")):
        run = compare.load_run(path)
        assert compare.protocol(run.config) == compare.protocol({**run.config, **run.extra})
        assert RunResult.from_json(stored["runs"][path.stem]) == run
    runs = {key: RunResult.from_json(record) for key, record in stored["runs"].items()}
    config = stored["config"]
    for label, scores in stored["summary"]["scores"].items():
        algo = next(a for a, spec in compare.ALGOS.items() if spec.label == label)
        for env_id, values in scores.items():
            cell = [runs[compare.run_key(algo, env_id, seed)] for seed in config["seeds"]]
            assert [final_score(r.mean_returns, config["final_evals"]) for r in cell] == pytest.approx(values)


def test_run_result_json_round_trip(tmp_path):
    run = RunResult(
        "epr", "Pendulum-v1", 3, [10, 20], [-1.5, -0.25], wall_s=2.5, config={"steps": 20}, extra={"host": "h"}
    )
    assert RunResult.from_json(json.loads(json.dumps(run.to_json()))) == run
    save_results(tmp_path / "r.json", {"epr@3": run}, [{"run": "epr"}], note="x")
    runs, summary = load_results(tmp_path / "r.json")
    assert runs == {"epr@3": run} and summary == [{"run": "epr"}]
    assert list(json.loads((tmp_path / "r.json").read_text())) == ["note", "summary", "runs"]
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


def test_converter_reads_the_old_schemas_and_is_idempotent(tmp_path):
    old_learning = {
        "summary": [{"run": "pendulum/sac", "seeds": 1}],
        "runs": {"pendulum/sac@0": {"run": "pendulum/sac", "env": "Pendulum-v1", "seed": 0, "timesteps": [1, 2],
                                    "mean_returns": [-3.0, -1.0], "wall_s": 4.0, "config": {"steps": 2}}},
    }  # fmt: skip
    old_exploration = {
        "config": {"env": "M-v0", "steps": 10, "goal": 90.0},
        "runs": [{"env": "M-v0", "seed": 1, "bonus_coef": 5.0, "seconds": 7.0, "final_eval": 95.0, "best_eval": 95.0,
                  "curve": [{"steps": 5, "eval_return": 1.0, "eval_std": 0.5, "best_train_return": None},
                            {"steps": 10, "eval_return": 95.0, "eval_std": 0.1, "best_train_return": 93.0}]}],
    }  # fmt: skip
    old_offline = {
        "args": {"gradient_steps": 4, "eval_every": 2},
        "behaviour": {"mean": -900.0, "std": 10.0},
        "runs": [{"beta": 1.0, "seed": 0, "final_eval": -200.0, "seconds": 3.0,
                  "curve": [{"gradient_steps": 2, "eval_return": -300.0, "eval_std": 1.0},
                            {"gradient_steps": 4, "eval_return": -200.0, "eval_std": 2.0}]}],
    }  # fmt: skip
    spec = dict(algo="sac", env="Pendulum-v1", seed=0, steps=2, eval_freq=1, eval_episodes=1, epr_config="e.yml", params=[])
    old_compare_run = {**spec, "threads": 1, "device": "cpu", "log_root": "/l", "timesteps": [1, 2],
                       "mean_returns": [-5.0, -4.0], "wall_s": 9.0, "host": "vm"}  # fmt: skip
    paths = {}
    for name, data in [("l", old_learning), ("x", old_exploration), ("o", old_offline), ("c", old_compare_run)]:
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps(data))
    assert all(convert_results.convert_file(p).startswith("converted") for p in paths.values())
    converted = {name: p.read_text() for name, p in paths.items()}
    assert all(convert_results.convert_file(p) == "already in the schema" for p in paths.values())
    assert {name: p.read_text() for name, p in paths.items()} == converted

    runs, summary = load_results(paths["l"])
    assert summary == old_learning["summary"]
    assert runs["pendulum/sac@0"] == RunResult("pendulum/sac", "Pendulum-v1", 0, [1, 2], [-3.0, -1.0], 4.0, {"steps": 2})
    runs, summary = load_results(paths["x"])
    assert runs["beta=5@1"].mean_returns == [1.0, 95.0] and runs["beta=5@1"].wall_s == 7.0
    assert runs["beta=5@1"].extra == {"eval_std": [0.5, 0.1], "best_train_return": [None, 93.0]}
    assert summary[0]["reached_goal"] == 1 and summary[0]["final_mean"] == 95.0
    runs, summary = load_results(paths["o"])
    run = runs["beta=1@0"]
    assert run.unit == "gradient steps" and run.timesteps == [2, 4] and run.extra["eval_std"] == [1.0, 2.0]
    assert run.config == {"beta": 1.0, "gradient_steps": 4, "eval_every": 2}
    assert [row["final_mean"] for row in summary] == [-900.0, -200.0]
    run = compare.load_run(paths["c"])
    assert run.config == compare.protocol(spec)
    assert run.extra == {"threads": 1, "device": "cpu", "log_root": "/l", "host": "vm"}
    assert compare.load_run(paths["c"]) == compare.run_result(old_compare_run)  # resumed alike, old or new schema
    # a derived number that does not match its curve is refused, not dropped
    bad = {**old_exploration, "runs": [{**old_exploration["runs"][0], "best_eval": 1.0}]}
    with pytest.raises(ValueError, match="best_eval"):
        convert_results.convert(bad)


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


def test_committed_compare_grid_resumes_and_rewrites_its_summary(tmp_path, capsys):
    """The converted run files are reused as they are (nothing to run, no Ray), and summarise to the stored table."""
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
