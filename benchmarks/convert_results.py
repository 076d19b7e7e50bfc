"""
Convert result files to the one result schema of :mod:`benchmarks.protocol` (in place, idempotent).

    python -m benchmarks.convert_results benchmarks/results/*.json benchmarks/results/compare/runs/*.json \\
        benchmarks/results/compare/compare.json

The schemas it reads, as the scripts wrote them before :class:`~benchmarks.protocol.RunResult`:

- ``learning`` / ``pomdp_learning``: ``{"summary", "runs": {key: {"run", "env", "seed", "timesteps",
  "mean_returns", "wall_s", "config", ...}}}`` (and pomdp's ``"partial"`` curves);
- ``exploration``: ``{"config", "runs": [{"env", "seed", "bonus_coef", "curve": [{"steps", "eval_return",
  "eval_std", "best_train_return"}], "seconds", "final_eval", "best_eval"}]}``;
- ``offline``: ``{"args", "behaviour", "behaviour_cloning", "runs": [{"beta", "seed", "curve":
  [{"gradient_steps", "eval_return", "eval_std"}], "final_eval", "seconds"}]}`` (``unit="gradient steps"``);
- ``compare``: a run file ``{spec..., "timesteps", "mean_returns", "wall_s", "host"}``, and ``compare.json`` whose
  ``"runs"`` are such records.

Every stored number is kept: the curves, the wall times and the settings go to the RunResult fields, the rest to
``extra`` (a run's ``final_eval`` / ``best_eval`` are its last / best evaluation: they are checked, then dropped);
the other top-level keys stay as they are, and so does a file's ``"summary"``. A file that has none (exploration,
offline) gets the summary of its script's ``summarize``. Files without learning curves (speed, bonus cost, ...) and
files already in the schema are left untouched.
"""

import argparse
import json
import pathlib
from typing import Any

from benchmarks.protocol import RunResult, is_run_record, save_results

# what each schema's run records look like
LEARNING, EXPLORATION, OFFLINE, COMPARE = "learning", "exploration", "offline", "compare"
OFFLINE_ENV = "Pendulum-v1"  # benchmarks.offline runs on Pendulum-v1 only (its files do not name the env)


def learning_run(record: dict[str, Any]) -> RunResult:
    """
    A run of ``benchmarks.learning`` / ``benchmarks.pomdp_learning`` in the old schema.

    :param record: ``{"run", "env", "seed", "timesteps", "mean_returns", "wall_s", "config", ...}``
    """
    fields = ("run", "env", "seed", "timesteps", "mean_returns", "wall_s", "config")
    return RunResult(
        algo=record["run"],
        env=record["env"],
        seed=record["seed"],
        timesteps=record["timesteps"],
        mean_returns=record["mean_returns"],
        wall_s=record.get("wall_s", float("nan")),
        config=record.get("config", {}),
        extra={key: value for key, value in record.items() if key not in fields},
    )


def partial_run(key: str, record: dict[str, Any], env_id: str) -> RunResult:
    """
    An unfinished run of ``benchmarks.pomdp_learning`` (its ``"partial"`` block) in the old schema.

    :param key: ``name@seed``
    :param record: ``{"num_timesteps", "timesteps", "mean_returns", "wall_s", "config"}``
    :param env_id: the file's env
    """
    name, seed = key.rsplit("@", 1)
    fields = ("timesteps", "mean_returns", "wall_s", "config")
    return RunResult(
        algo=name,
        env=env_id,
        seed=int(seed),
        timesteps=record["timesteps"],
        mean_returns=record["mean_returns"],
        wall_s=record.get("wall_s", float("nan")),
        config=record.get("config", {}),
        extra={k: v for k, v in record.items() if k not in fields},
    )


def _check_derived(record: dict[str, Any], returns: list[float]) -> None:
    """``final_eval`` / ``best_eval`` are the last / best evaluation: check before dropping them."""
    if "final_eval" in record and record["final_eval"] != returns[-1]:
        raise ValueError(f"final_eval {record['final_eval']} is not the last evaluation {returns[-1]}")
    if "best_eval" in record and record["best_eval"] != max(returns):
        raise ValueError(f"best_eval {record['best_eval']} is not the best evaluation {max(returns)}")


def exploration_run(record: dict[str, Any], config: dict[str, Any]) -> RunResult:
    """
    A run of ``benchmarks.exploration`` in the old schema.

    :param record: ``{"env", "seed", "bonus_coef", "curve", "seconds", "final_eval", "best_eval"}``
    :param config: the file's ``"config"``
    """
    from benchmarks.exploration import setting

    curve = record["curve"]
    returns = [point["eval_return"] for point in curve]
    _check_derived(record, returns)
    known = ("env", "seed", "bonus_coef", "curve", "seconds", "final_eval", "best_eval")
    extra = {
        "eval_std": [point.get("eval_std") for point in curve],
        "best_train_return": [point.get("best_train_return") for point in curve],
        **{key: value for key, value in record.items() if key not in known},
    }
    run_config = {"bonus_coef": record["bonus_coef"], **({"steps": config["steps"]} if "steps" in config else {})}
    return RunResult(
        algo=setting(record["bonus_coef"]),
        env=record["env"],
        seed=record["seed"],
        timesteps=[point["steps"] for point in curve],
        mean_returns=returns,
        wall_s=record.get("seconds", float("nan")),
        config=run_config,
        extra=extra,
    )


def offline_run(record: dict[str, Any], args: dict[str, Any]) -> RunResult:
    """
    A run of ``benchmarks.offline`` in the old schema.

    :param record: ``{"beta", "seed", "curve", "final_eval", "seconds"}``
    :param args: the file's ``"args"`` (the command line)
    """
    from benchmarks.offline import setting

    curve = record["curve"]
    returns = [point["eval_return"] for point in curve]
    _check_derived(record, returns)
    known = ("beta", "seed", "curve", "seconds", "final_eval")
    keys = ("gradient_steps", "eval_every", "eval_episodes", "ridge", "refresh_interval")
    return RunResult(
        algo=setting(record["beta"]),
        env=OFFLINE_ENV,
        seed=record["seed"],
        timesteps=[point["gradient_steps"] for point in curve],
        mean_returns=returns,
        wall_s=record.get("seconds", float("nan")),
        config={"beta": record["beta"], **{key: args[key] for key in keys if key in args}},
        unit="gradient steps",
        extra={"eval_std": [point.get("eval_std") for point in curve], **{k: v for k, v in record.items() if k not in known}},
    )


def schema_of(data: Any) -> str | None:
    """
    Which old schema a result file is in.

    :param data: the file's JSON
    :return: ``"new"`` (already RunResult), one of the old schemas, ``"compare run"``, or None (no learning curves)
    """
    if not isinstance(data, dict):
        return None
    if "runs" not in data:
        if is_run_record(data):
            return "new"
        return "compare run" if {"algo", "env", "seed", "timesteps", "mean_returns"} <= set(data) else None
    runs = data["runs"]
    records = list(runs.values()) if isinstance(runs, dict) else list(runs)
    partial = list(data.get("partial", {}).values()) if isinstance(data.get("partial"), dict) else []
    if all(is_run_record(r) for r in records + partial):
        return "new"
    first = next(r for r in records + partial if not is_run_record(r))
    if isinstance(runs, dict) and ("run" in first or "num_timesteps" in first):
        return LEARNING
    if isinstance(runs, dict) and "algo" in first:
        return COMPARE
    if isinstance(runs, list) and "bonus_coef" in first and "curve" in first:
        return EXPLORATION
    if isinstance(runs, list) and "beta" in first and "curve" in first:
        return OFFLINE
    raise ValueError(f"unknown result schema (a run record has keys {sorted(first)})")


def _keyed(runs: list[RunResult]) -> dict[str, RunResult]:
    """Runs keyed ``algo@seed``, as the scripts key them."""
    out: dict[str, RunResult] = {}
    for run in runs:
        key = f"{run.algo}@{run.seed}"
        if key in out:
            raise ValueError(f"two runs {key} in one file")
        out[key] = run
    return out


def convert(data: dict[str, Any]) -> tuple[dict[str, Any] | None, str]:
    """
    The file's content in the schema of :mod:`benchmarks.protocol`.

    :param data: the JSON of a result file
    :return: the new content (None when the file is left as it is) and what was done
    """
    from benchmarks import compare

    schema = schema_of(data)
    if schema is None:
        return None, "no learning curves: left as it is"
    if schema == "new":
        return None, "already in the schema"
    if schema == "compare run":
        return compare.run_result(data).to_json(), "converted (compare run file)"
    header = {key: value for key, value in data.items() if key not in ("summary", "runs")}
    if schema == LEARNING:
        runs = {key: RunResult.from_json(r) if is_run_record(r) else learning_run(r) for key, r in data["runs"].items()}
        if isinstance(header.get("partial"), dict):
            header["partial"] = {
                key: record if is_run_record(record) else partial_run(key, record, data.get("env", "")).to_json()
                for key, record in header["partial"].items()
            }
        summary = data.get("summary")
    elif schema == COMPARE:
        runs = {key: RunResult.from_json(r) if is_run_record(r) else compare.run_result(r) for key, r in data["runs"].items()}
        summary = data.get("summary")
    elif schema == EXPLORATION:
        from benchmarks import exploration

        runs = _keyed([exploration_run(record, data.get("config", {})) for record in data["runs"]])
        summary = data["summary"] if "summary" in data else exploration.summarize(runs, data["config"]["goal"])
    else:
        from benchmarks import offline

        args = data.get("args", {})
        runs = _keyed([offline_run(record, args) for record in data["runs"]])
        summary = (
            data["summary"]
            if "summary" in data
            else offline.summarize(runs, data["behaviour"], data.get("behaviour_cloning", []))
        )
    return {**header, "summary": summary, "runs": {key: run.to_json() for key, run in runs.items()}}, f"converted ({schema})"


def convert_file(path: pathlib.Path) -> str:
    """
    Convert one result file in place (nothing is written when it needs no conversion).

    :param path: a JSON result file
    :return: what was done
    """
    data = json.loads(path.read_text())
    new, what = convert(data)
    if new is not None:
        if "runs" in new and "summary" in new:
            runs = {key: RunResult.from_json(record) for key, record in new["runs"].items()}
            header = {key: value for key, value in new.items() if key not in ("summary", "runs")}
            save_results(path, runs, new["summary"], **header)
        else:
            path.write_text(json.dumps(new, indent=1))
    return what


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: the result files (default: the command line)
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", type=pathlib.Path)
    args = parser.parse_args(argv)
    for path in args.files:
        print(f"{path}: {convert_file(path)}")


if __name__ == "__main__":
    main()
