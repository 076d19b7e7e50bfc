"""benchmarks.grid_queue: job files, claims, and a real run of benchmarks.compare committed to a git checkout."""

import os
import pathlib
import subprocess
import sys

import pytest

from benchmarks import grid_queue

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_job_file_lines_and_refusals(tmp_path):
    jobs = tmp_path / "jobs.txt"
    jobs.write_text("# the MDP check\ntest_mdp epr HalfCheetah-v5 4 --params compile_update:True  # EPR\n\n"
                    "compare_novel sac_gru Walker2dNoVel-v5 3\n")  # fmt: skip
    first, second = grid_queue.read_jobs(jobs)
    assert (first.out, first.algo, first.env, first.seed) == ("test_mdp", "epr", "HalfCheetah-v5", 4)
    assert first.options == ("--params", "compile_update:True")
    assert first.run_file == pathlib.Path("benchmarks/results/test_mdp/runs/epr__HalfCheetah-v5__4.json")
    assert second.options == () and second.name == "sac_gru__Walker2dNoVel-v5__3"
    command = grid_queue.compare_command(first)
    assert command[command.index("--out") + 1] == str(pathlib.Path("benchmarks/results/test_mdp"))
    assert command[command.index("--num-cpus") + 1] == "1" and command[-2:] == ["--params", "compile_update:True"]

    for line, message in (
        ("test_mdp epr HalfCheetah-v5", "expected 'OUT ALGO ENV SEED"),
        ("test_mdp epr HalfCheetah-v5 four", "expected 'OUT ALGO ENV SEED"),
        ("test_mdp epr HalfCheetah-v5 4 --seeds 5", "set by the queue"),
        ("test_mdp epr HalfCheetah-v5 4\ntest_mdp epr HalfCheetah-v5 4 --verbose", "already in the queue"),
    ):
        jobs.write_text(line + "\n")
        with pytest.raises(ValueError, match=message):
            grid_queue.read_jobs(jobs)


def test_claims_of_live_workers_hold_and_of_dead_ones_are_taken_over(tmp_path):
    live = tmp_path / "live"
    assert grid_queue.take_claim(live)
    assert (live / "pid").read_text() == str(os.getpid())
    assert not grid_queue.take_claim(live)  # this process is alive

    finished = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = tmp_path / "dead"
    dead.mkdir()
    (dead / "pid").write_text(finished.stdout.strip())
    assert grid_queue.take_claim(dead)
    assert (dead / "pid").read_text() == str(os.getpid())


@pytest.mark.slow
def test_queue_runs_commits_and_resumes(tmp_path):
    """One real run: compare runs it in the frozen checkout, its file is committed alone; a restart runs nothing."""
    checkout = tmp_path / "main"
    checkout.mkdir()
    git = ["git", "-C", str(checkout)]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "start"],
                   check=True)  # fmt: skip
    (checkout / "unrelated.txt").write_text("not committed by the queue")
    jobs = tmp_path / "jobs.txt"
    jobs.write_text("grid sac Pendulum-v1 0 --steps 200 --eval-freq 100 --eval-episodes 1 --final-evals 1 "
                    "--params learning_starts:50 batch_size:32\n")  # fmt: skip
    frozen = tmp_path / "frozen"  # stands for the frozen worktree: compare writes its results here
    frozen.mkdir()
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}  # a local Ray instance
    env.update(OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0", GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t",
               GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t",
               PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))  # fmt: skip
    command = [sys.executable, "-m", "benchmarks.grid_queue", "--jobs", str(jobs), "--commit-to", str(checkout),
               "--message-prefix", "Grid: "]  # fmt: skip
    run_file = checkout / "benchmarks/results/grid/runs/sac__Pendulum-v1__0.json"
    for _ in range(3):  # a run that fails (a local Ray start that timed out on a busy machine) is tried again
        result = subprocess.run(command, cwd=frozen, capture_output=True, text=True, env=env, timeout=1200)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        if run_file.exists():
            break
    assert run_file.exists(), result.stdout[-3000:]
    assert run_file.read_bytes() == (frozen / "benchmarks/results/grid/runs/sac__Pendulum-v1__0.json").read_bytes()
    log = subprocess.run([*git, "log", "--format=%s", "--name-only", "-1"], capture_output=True, text=True).stdout
    assert log.split() == ["Grid:", "run", "sac__Pendulum-v1__0", "(grid)", str(run_file.relative_to(checkout))]
    status = subprocess.run([*git, "status", "--porcelain"], capture_output=True, text=True).stdout
    assert status.strip() == "?? unrelated.txt"  # nothing else was added or committed

    again = subprocess.run(command, cwd=frozen, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0 and "start" not in again.stdout  # the landed run is not run again
    count = subprocess.run([*git, "rev-list", "--count", "HEAD"], capture_output=True, text=True).stdout
    assert count.strip() == "2"


def test_queue_refuses_a_target_that_is_not_a_checkout(tmp_path):
    jobs = tmp_path / "jobs.txt"
    jobs.write_text("grid sac Pendulum-v1 0\n")
    with pytest.raises(ValueError, match="is not a git checkout"):
        grid_queue.main(["--jobs", str(jobs), "--commit-to", str(tmp_path)])


def test_stored_job_files_name_known_algorithms_and_envs():
    """A typo in a stored queue would show only when its run starts, hours into a grid: each line is checked here."""
    import gymnasium as gym

    import sb3_epr  # noqa: F401  (registers the masked-velocity envs)
    from benchmarks import compare

    files = sorted((ROOT / "benchmarks" / "queues").glob("*.txt"))
    assert files
    for path in files:
        for job in grid_queue.read_jobs(path):
            assert job.algo in compare.ALGOS, (path.name, job.algo)
            assert job.env in gym.registry, (path.name, job.env)
