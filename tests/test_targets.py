"""benchmarks.targets: the test grid's targets from stored run files, and its refusals."""

import pytest

from benchmarks import targets
from tests.test_cross_grid import write_run  # one writer of run files for the report scripts' tests


def write_grid(root, name: str, algo: str, env: str, scores: list[float]) -> str:
    for seed, score in enumerate(scores):
        write_run(root / name, algo, seed, [0.0, score], env=env)
    return str(root / name / "runs" / f"{algo}__*.json")


def five(start: float) -> list[float]:
    return [start + k for k in range(5)]  # IQM: start + 2, worst seed: start


def grids(root) -> list[str]:
    """A-v0 is the env of the 1.5x and the sequence baselines' targets, B-v0 the 1x one, M-v0 the MDP check."""
    for env, epr, history, gru, transformer in [("A-v0", 30, 20, 10, 40), ("B-v0", 10, 5, 0, 100)]:
        write_grid(root, "epr", "epr", env, five(epr))
        write_grid(root, "history", "sac_history", env, five(history))
        write_grid(root, "gru", "sac_gru", env, five(gru))
        write_grid(root, "transformer", "sac_transformer", env, five(transformer))
    write_grid(root, "epr_mdp", "epr", "M-v0", five(100))
    write_grid(root, "sac_mdp", "sac", "M-v0", five(50))
    runs = {name: str(root / name / "runs" / "*.json") for name in
            ["epr", "history", "gru", "transformer", "epr_mdp", "sac_mdp"]}
    return [
        "--epr", runs["epr"], "--history", runs["history"], "--gru", runs["gru"], "--transformer", runs["transformer"],
        "--epr-mdp", runs["epr_mdp"], "--sac", runs["sac_mdp"], "--history-multiple", "A-v0=1.5", "B-v0=1",
        "--sequence-env", "A-v0", "--final-evals", "1", "--reps", "200", "--out", str(root / "out"),
    ]  # fmt: skip


def test_each_target_is_met_or_missed_by_its_margin(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("before\n<!-- t:start -->\nold\n<!-- t:end -->\nafter\n")
    report = targets.main([*grids(tmp_path), "--docs-page", str(page), "--docs-block", "t"])
    lines = {line["target"]: line for line in report["lines"]}
    ratio = lines["`A-v0`: IQM ≥ 1.5x SAC+history's 22.0 (= 33.0)"]
    assert ratio["threshold"] == pytest.approx(33.0) and ratio["measured"] == pytest.approx(32.0)
    assert ratio["verdict"] == "missed by 3 %" and not ratio["met"]  # 1 - 32 / 33
    sequence = lines["`A-v0`: IQM ≥ the best of SAC+GRU and SAC+Transformer (SAC+Transformer, 42.0)"]
    assert sequence["verdict"] == "missed by 24 %"  # 1 - 32 / 42
    assert lines["`B-v0`: IQM ≥ 1x SAC+history's 7.0 (= 7.0)"]["met"]
    over_both = "over `A-v0`, `B-v0` ≥ 0.6"
    assert lines[f"P(EPR > SAC+history) {over_both}"]["measured"] == pytest.approx(1.0)
    assert lines[f"P(EPR > SAC+GRU) {over_both}"]["met"]
    transformer = lines[f"P(EPR > SAC+Transformer) {over_both}"]
    assert transformer["measured"] == pytest.approx(0.0) and transformer["verdict"] == "missed by 0.60"
    assert lines["worst seed ≥ SAC+history's worst, `A-v0` (20.0)"]["measured"] == pytest.approx(30.0)
    assert lines["worst seed ≥ SAC+history's worst, `B-v0` (5.0)"]["met"]
    mdp = lines["`M-v0`: IQM ≥ SAC's (52.0)"]
    assert mdp["met"] and "P(EPR > SAC) = 1.00" in mdp["measured_text"]
    assert report["met"] == 6 and len(lines) == 9 and not report["provisional"]
    text = page.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    assert "(complete): 6 of 9 met" in text
    assert "| `A-v0`: IQM ≥ 1.5x SAC+history's 22.0 (= 33.0) | 32.0, 1.45x | missed by 3 % |" in text


def test_refusals(tmp_path):
    args = grids(tmp_path)
    with pytest.raises(ValueError, match="ENV=X with X a number > 0"):
        targets.main([*args, "--history-multiple", "A-v0"])
    with pytest.raises(ValueError, match="ENV=X with X a number > 0"):
        targets.main([*args, "--history-multiple", "A-v0=-1"])
    with pytest.raises(ValueError, match="EPR has no run on C-v0"):
        targets.main([*args, "--history-multiple", "A-v0=1.5", "C-v0=1"])
    write_run(tmp_path / "long", "epr", 0, [0.0, 1.0], steps=400)
    with pytest.raises(ValueError, match="steps"):  # another protocol than the baselines'
        targets.main([*args, "--epr", str(tmp_path / "long" / "runs" / "*.json")])


def test_a_grid_still_landing_is_provisional(tmp_path):
    args = grids(tmp_path)
    (tmp_path / "epr" / "runs" / "epr__B-v0__4.json").unlink()
    report = targets.main(args)
    assert report["provisional"]
    text = (tmp_path / "out" / "targets.md").read_text()
    assert "(provisional, 14 of 15 EPR runs landed)" in text and "B-v0 0, 1, 2, 3;" in text


def test_each_baseline_counts_at_the_better_of_its_settings(tmp_path):
    args = grids(tmp_path)
    # A second SAC+history setting: better than the first on A-v0 (IQM 32 against 22), worse on B-v0 (3 against 7)
    write_grid(tmp_path, "history_utd2", "sac_history", "A-v0", five(30))
    write_grid(tmp_path, "history_utd2", "sac_history", "B-v0", five(1))
    write_grid(tmp_path, "sac_mdp_utd2", "sac", "M-v0", five(200))
    second = ["--history", str(tmp_path / "history_utd2" / "runs" / "*.json"),
              "--sac", str(tmp_path / "sac_mdp_utd2" / "runs" / "*.json")]  # fmt: skip
    report = targets.main([*args, *second])
    lines = {line["target"]: line for line in report["lines"]}
    assert "`A-v0`: IQM ≥ 1.5x SAC+history's 32.0 (= 48.0)" in lines  # the better setting on A-v0
    assert "`B-v0`: IQM ≥ 1x SAC+history's 7.0 (= 7.0)" in lines  # the first setting stays the better on B-v0
    assert lines["worst seed ≥ SAC+history's worst, `A-v0` (30.0)"]["met"]
    assert not lines["`M-v0`: IQM ≥ SAC's (202.0)"]["met"]
    assert report["settings"]["SAC+history"] == {"A-v0": "history_utd2", "B-v0": "history"}
    text = (tmp_path / "out" / "targets.md").read_text()
    assert "SAC+history A-v0: history_utd2, B-v0: history; SAC M-v0: sac_mdp_utd2." in text
    assert "SAC+GRU A-v0" not in text  # a baseline with one setting is not named
    with pytest.raises(ValueError, match="two settings read the same grid folders"):
        targets.main([*args, "--history", str(tmp_path / "history" / "runs" / "*.json")])


def test_a_baseline_setting_still_landing_is_provisional(tmp_path):
    args = grids(tmp_path)
    write_grid(tmp_path, "history_utd2", "sac_history", "A-v0", [21.0, 22.0])  # two seeds, and none on B-v0
    report = targets.main([*args, "--history", str(tmp_path / "history_utd2" / "runs" / "*.json")])
    assert report["provisional"]
    text = (tmp_path / "out" / "targets.md").read_text()
    assert "(provisional, baselines still landing: SAC+history (history_utd2): A-v0 0, 1; B-v0 none)" in text
    assert report["settings"]["SAC+history"] == {"A-v0": "history", "B-v0": "history"}  # IQM 21.5 < 22
