"""benchmarks.tuning_budget: every configuration tried, from stored run files, and its refusals."""

import json

import pytest
from scipy.stats import trim_mean

from benchmarks import tuning_budget
from tests.test_cross_grid import write_run  # one writer of run files for the report scripts' tests


def write_rows(path, *lines: str) -> None:
    path.write_text("# stage, configuration, glob\n\n" + "\n".join(lines) + "\n")


def test_lines_per_env_and_budget_with_totals_and_the_docs_block(tmp_path):
    scores = [5.0, 1.0, 9.0, 3.0, 7.0]
    for seed, score in enumerate(scores):
        write_run(tmp_path / "final", "epr", seed, [0.0, score], params=["policy_kwargs:dict(n_critics=3)"])
    write_run(tmp_path / "final", "epr", 0, [0.0, 0.0, 0.0, 2.0], env="B-v0", params=["policy_kwargs:dict(n_critics=3)"])
    write_run(tmp_path / "base", "sac", 0, [0.0, 4.0])
    rows = tmp_path / "rows.txt"
    write_rows(
        rows,
        f"\"round 1 finalist\" \"EPR, three heads\" '{tmp_path}/final/runs/*.json'",
        f"\"round 1 finalist\" SAC '{tmp_path}/base/runs/*.json'",
    )
    page = tmp_path / "page.md"
    page.write_text("before\n<!-- budget:start -->\nold\n<!-- budget:end -->\nafter\n")
    report = tuning_budget.main([
        "--rows", str(rows), "--final-evals", "1", "--out", str(tmp_path / "out"),
        "--docs-page", str(page), "--docs-block", "budget",
    ])  # fmt: skip
    lines = report["lines"]
    assert [(line["configuration"], line["env"], line["steps"]) for line in lines] == [
        ("EPR, three heads", "A-v0", 200),
        ("EPR, three heads", "B-v0", 400),
        ("SAC", "A-v0", 200),
    ]
    assert lines[0]["seeds"] == [0, 1, 2, 3, 4]
    assert lines[0]["scores"] == scores
    assert lines[0]["iqm"] == pytest.approx(trim_mean(scores, 0.25))  # the middle three of five
    assert lines[0]["params"] == '"policy_kwargs:dict(n_critics=3)"'
    assert lines[2]["params"] == ""
    assert report["total"] == {"runs": 7, "env_steps": 5 * 200 + 400 + 200, "wall_s": pytest.approx(70.0)}
    text = page.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    assert '| round 1 finalist | SAC | A-v0 | 200 | 0 | 4.0 | 4.0 | none |' in text
    assert "| **all** |" in text and "7 runs" in text
    assert json.loads((tmp_path / "out" / "tuning_budget.json").read_text())["total"]["runs"] == 7


def test_refusals(tmp_path):
    write_run(tmp_path / "mixed", "epr", 0, [1.0], params=["learning_starts:100"])
    write_run(tmp_path / "mixed", "epr", 1, [1.0])
    rows = tmp_path / "rows.txt"
    write_rows(rows, f"stage mixed '{tmp_path}/mixed/runs/*.json'")
    with pytest.raises(ValueError, match="different --params"):
        tuning_budget.main(["--rows", str(rows), "--out", str(tmp_path / "out")])
    write_rows(rows, "stage 'no glob'")
    with pytest.raises(ValueError, match=r"rows.txt:3: expected three fields"):
        tuning_budget.main(["--rows", str(rows), "--out", str(tmp_path / "out")])
    write_rows(rows, f"stage one '{tmp_path}/mixed/runs/epr__A-v0__0.json'", f"stage one '{tmp_path}/none/*.json'")
    with pytest.raises(ValueError, match="listed twice"):
        tuning_budget.main(["--rows", str(rows), "--out", str(tmp_path / "out")])
    write_rows(rows, f"stage typo '{tmp_path}/none/runs/*.json'")
    with pytest.raises(ValueError, match="no run file matches"):
        tuning_budget.main(["--rows", str(rows), "--out", str(tmp_path / "out")])
    write_rows(rows)
    with pytest.raises(ValueError, match="lists no row"):
        tuning_budget.main(["--rows", str(rows), "--out", str(tmp_path / "out")])
