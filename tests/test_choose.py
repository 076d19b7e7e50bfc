"""benchmarks.choose: a tuning round's rule applied to stored runs, and its refusals."""

import json

import pytest

from benchmarks import choose
from tests.test_cross_grid import write_run  # one writer of run files for the report scripts' tests


def scores(*values: float) -> dict[int, float]:
    return dict(enumerate(values))


BASELINE = {"A-v0": scores(100.0, 100.0, 100.0), "B-v0": scores(200.0, 200.0, 200.0)}


def test_highest_mean_ratio_wins():
    candidates = {
        "old": {"A-v0": scores(110.0, 110.0, 110.0), "B-v0": scores(220.0, 220.0, 220.0)},  # 1.1 on both
        "new": {"A-v0": scores(150.0, 150.0, 150.0), "B-v0": scores(200.0, 200.0, 200.0)},  # 1.5 and 1.0: 1.25
    }
    result = choose.choose(BASELINE, candidates, incumbent="old")
    assert result["winner"] == "new"
    assert result["candidates"]["new"]["score"] == pytest.approx(1.25)
    assert result["candidates"]["old"]["score"] == pytest.approx(1.1)
    assert result["tied"] == ["new"]
    assert result["complete"]


def test_a_tie_goes_to_the_higher_worst_seed():
    candidates = {
        # mean ratio 1.5 but one seed far down: worst 20 / 100 = 0.2
        "spiky": {"A-v0": scores(20.0, 150.0, 150.0, 150.0, 300.0)},
        # mean ratio 1.45 (within 5 % of 1.5), worst 140 / 100 = 1.4
        "steady": {"A-v0": scores(140.0, 145.0, 145.0, 145.0, 150.0)},
    }
    result = choose.choose({"A-v0": scores(100.0, 100.0, 100.0)}, candidates, incumbent="spiky")
    assert result["candidates"]["spiky"]["score"] == pytest.approx(1.5)
    assert result["candidates"]["steady"]["score"] == pytest.approx(1.45)
    assert set(result["tied"]) == {"spiky", "steady"}
    assert result["winner"] == "steady"
    assert result["candidates"]["steady"]["worst"] == pytest.approx(1.4)
    # outside a 1 % band the higher mean wins whatever its worst seed
    assert choose.choose({"A-v0": scores(100.0)}, candidates, incumbent="steady", tie=0.01)["winner"] == "spiky"


def test_the_incumbent_stays_on_an_exact_tie():
    same = {"A-v0": scores(120.0, 130.0, 140.0)}
    for incumbent in ("x", "y"):
        result = choose.choose({"A-v0": scores(100.0)}, {"x": same, "y": same}, incumbent=incumbent)
        assert result["winner"] == incumbent


def test_missing_seeds_make_the_verdict_provisional():
    candidates = {"x": {"A-v0": scores(120.0, 130.0)}, "y": {"A-v0": scores(100.0, 100.0, 100.0)}}
    result = choose.choose({"A-v0": scores(100.0)}, candidates, incumbent="y", seeds=[0, 1, 2])
    assert not result["complete"]
    assert result["missing"] == {"x": {"A-v0": [2]}}


def test_refusals():
    good = {"A-v0": scores(1.0)}
    with pytest.raises(ValueError, match="incumbent 'z' is not a candidate"):
        choose.choose({"A-v0": scores(100.0)}, {"x": good}, incumbent="z")
    with pytest.raises(ValueError, match=r"baseline's IQM on A-v0 is -5\.0"):
        choose.choose({"A-v0": scores(-5.0)}, {"x": good}, incumbent="x")
    with pytest.raises(ValueError, match=r"candidate 'y' has no runs on \['B-v0'\]"):
        choose.choose(BASELINE, {"x": {"A-v0": scores(1.0), "B-v0": scores(1.0)}, "y": good}, incumbent="x")
    with pytest.raises(ValueError, match="tie must be in"):
        choose.choose(BASELINE, {"x": good}, incumbent="x", tie=-0.1)


def test_main_reads_run_files_and_writes_the_docs_block(tmp_path):
    for seed in range(3):
        write_run(tmp_path / "base", "sac", seed, [0.0, 0.0, 100.0, 100.0])  # a score of 100 (last 2 evaluations)
        write_run(tmp_path / "c1", "epr", seed, [0.0, 0.0, 90.0, 90.0])
        write_run(tmp_path / "c2", "epr", seed, [0.0, 0.0, 130.0, 130.0 + seed])
    page = tmp_path / "page.md"
    page.write_text("before\n<!-- rule:start -->\nold\n<!-- rule:end -->\nafter\n")
    report = choose.main([
        "--baseline", "SAC", str(tmp_path / "base" / "runs" / "*.json"),
        "--candidate", "one", str(tmp_path / "c1" / "runs" / "*.json"),
        "--candidate", "two", str(tmp_path / "c2" / "runs" / "*.json"),
        "--incumbent", "one", "--final-evals", "2", "--seeds", "0", "1", "2", "3",
        "--out", str(tmp_path / "out"), "--docs-page", str(page), "--docs-block", "rule",
    ])  # fmt: skip
    result = report["result"]
    assert result["winner"] == "two"
    assert result["candidates"]["two"]["per_env"]["A-v0"]["worst_seed"] == pytest.approx(130.0)
    assert result["candidates"]["one"]["score"] == pytest.approx(0.9)
    assert result["missing"] == {"one": {"A-v0": [3]}, "two": {"A-v0": [3]}}  # seed 3 asked for, not stored
    text = page.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    assert "**Provisional**" in text and "Leading now: two" in text
    assert json.loads((tmp_path / "out" / "choose.json").read_text())["result"]["winner"] == "two"


def test_an_env_from_another_grid_at_its_own_budget(tmp_path):
    """A label given twice takes both globs' runs; B-v0 runs at twice A-v0's steps; one env mixing budgets is refused."""
    for seed in range(2):
        write_run(tmp_path / "base", "sac", seed, [100.0, 100.0])
        write_run(tmp_path / "pilot", "sac", seed, [50.0, 50.0], env="B-v0", steps=800)
        write_run(tmp_path / "c1", "epr", seed, [120.0, 120.0])
        write_run(tmp_path / "pilot", "epr", seed, [40.0, 40.0], env="B-v0", steps=800)
    pairs = [
        "--baseline", "SAC", str(tmp_path / "base" / "runs" / "*.json"),
        "--baseline", "SAC", str(tmp_path / "pilot" / "runs" / "sac__*.json"),
        "--candidate", "one", str(tmp_path / "c1" / "runs" / "*.json"),
        "--candidate", "one", str(tmp_path / "pilot" / "runs" / "epr__*.json"),
        "--incumbent", "one", "--final-evals", "2", "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    result = choose.main(pairs)["result"]
    assert result["envs"] == ["A-v0", "B-v0"]
    assert result["candidates"]["one"]["score"] == pytest.approx((1.2 + 0.8) / 2)
    assert "B-v0 at 800 env steps" in (tmp_path / "out" / "choose.md").read_text()
    with pytest.raises(ValueError, match=r"two runs of \(env, seed\)"):
        choose.main([*pairs, "--candidate", "one", str(tmp_path / "c1" / "runs" / "*.json")])
    write_run(tmp_path / "c2", "epr", 0, [1.0, 1.0], env="B-v0", steps=400)
    with pytest.raises(ValueError, match="steps=400"):
        choose.main([*pairs, "--candidate", "two", str(tmp_path / "c1" / "runs" / "*.json"),
                             "--candidate", "two", str(tmp_path / "c2" / "runs" / "*.json")])
    with pytest.raises(ValueError, match="one baseline, under one label"):
        choose.main([*pairs, "--baseline", "other", str(tmp_path / "base" / "runs" / "*.json")])
