"""
A queue of ``benchmarks.compare`` runs that outlives a session: several workers share one job file, each run is
committed to a checkout as soon as it lands, and a restarted queue goes on from the runs already there.

A long grid runs from a checkout frozen at the commit under test (a ``git worktree``), so that other work never
changes the code of a running grid; the run files go to another checkout (``--commit-to``, usually the main one),
one commit per run. Start one worker per core, each with one torch thread::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python -m benchmarks.grid_queue --jobs jobs.txt --commit-to ../main

from the frozen checkout. The job file holds one run per line, ``OUT ALGO ENV SEED [compare options]`` (``OUT``
being the grid's folder under ``benchmarks/results``; ``#`` starts a comment), for example::

    test19_mdp epr HalfCheetah-v5 4 --diagnostics --params compile_update:True

A run is skipped when its file is already in ``--commit-to`` or another worker has claimed it (a folder in
``--claims``) whose process is alive; a run that fails releases its claim, and the claims of a worker that died
(a cut session) are taken over, so the next start of the queue tries those runs again.
"""

import argparse
import fcntl
import os
import pathlib
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from datetime import datetime, timezone

from benchmarks.compare import run_key

RESULTS = pathlib.Path("benchmarks") / "results"


@dataclass(frozen=True)
class Job:
    """One run of the queue: the grid folder it belongs to and the ``compare`` arguments that run it."""

    out: str
    algo: str
    env: str
    seed: int
    options: tuple[str, ...]

    @property
    def name(self) -> str:
        return run_key(self.algo, self.env, self.seed)

    @property
    def run_file(self) -> pathlib.Path:
        """The run file's path relative to a checkout."""
        return RESULTS / self.out / "runs" / f"{self.name}.json"


def read_jobs(path: pathlib.Path) -> list[Job]:
    """
    Parse a job file: ``OUT ALGO ENV SEED [compare options]`` per line, ``#`` comments and blank lines ignored.

    :raises ValueError: a line with fewer than four fields, a seed that is not an integer, an option that
        ``grid_queue`` sets itself, or the same run twice
    """
    jobs, seen = [], set()
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fields = shlex.split(line, comments=True)
        if not fields:
            continue
        if len(fields) < 4 or not fields[3].lstrip("-").isdigit():
            raise ValueError(f"{path}:{number}: expected 'OUT ALGO ENV SEED [compare options]', got {line!r}")
        owned = {"--algos", "--envs", "--seeds", "--out", "--num-cpus"} & set(fields[4:])
        if owned:
            raise ValueError(f"{path}:{number}: {sorted(owned)} are set by the queue from the line's first fields")
        job = Job(fields[0], fields[1], fields[2], int(fields[3]), tuple(fields[4:]))
        if (job.out, job.name) in seen:
            raise ValueError(f"{path}:{number}: {job.name} in {job.out} is already in the queue")
        seen.add((job.out, job.name))
        jobs.append(job)
    return jobs


def compare_command(job: Job) -> list[str]:
    """The ``benchmarks.compare`` command line of one run (one Ray CPU: one run per worker)."""
    return [
        sys.executable, "-m", "benchmarks.compare", "--algos", job.algo, "--envs", job.env, "--seeds", str(job.seed),
        "--num-cpus", "1", "--out", str(RESULTS / job.out), *job.options,
    ]  # fmt: skip


def commit_run(job: Job, source: pathlib.Path, checkout: pathlib.Path, lock_file: pathlib.Path,
               message_prefix: str = "") -> None:
    """Copy a landed run file into ``checkout`` and commit that file alone (other workers wait on ``lock_file``)."""
    target = checkout / job.run_file
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_file, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        shutil.copyfile(source, target)
        git = ["git", "-C", str(checkout)]
        subprocess.run([*git, "add", "--", str(job.run_file)], check=True)
        message = f"{message_prefix}run {job.name} ({job.out})"
        subprocess.run([*git, "commit", "-q", "-m", message, "--", str(job.run_file)], check=True)


def take_claim(claim: pathlib.Path) -> bool:
    """
    Claim a run: create its folder, holding this worker's process id. A claim whose worker has died (a session cut
    or a killed worker) is taken over; a live worker's claim is not.
    """
    try:
        claim.mkdir()
    except FileExistsError:
        try:
            os.kill(int((claim / "pid").read_text()), 0)
            return False  # its worker is alive
        except ProcessLookupError:
            pass  # its worker died: take the run over
        except (FileNotFoundError, ValueError):
            return False  # being claimed right now
    (claim / "pid").write_text(str(os.getpid()))
    return True


def log(message: str) -> None:
    print(f"{datetime.now(timezone.utc):%Y-%m-%dT%H:%M:%S} {message}", flush=True)


def work(jobs: list[Job], checkout: pathlib.Path, claims: pathlib.Path, message_prefix: str = "") -> list[str]:
    """
    Run the queue's jobs in order, skipping those already committed or claimed, until none is left.

    :param jobs: the queue
    :param checkout: the checkout that receives and commits the run files
    :param claims: the folder of claims, shared by the workers; each run's output goes there too
    :param message_prefix: put before each commit message
    :return: the names of the runs this worker committed
    """
    claims.mkdir(parents=True, exist_ok=True)
    done = []
    for job in jobs:
        claim = claims / f"{job.out}__{job.name}"
        if (checkout / job.run_file).exists():
            continue
        if not take_claim(claim):
            continue
        log(f"start {job.name} ({job.out})")
        with open(claims / f"{job.out}__{job.name}.log", "w") as output:
            code = subprocess.run(compare_command(job), stdout=output, stderr=subprocess.STDOUT).returncode
        if code == 0 and job.run_file.exists():
            commit_run(job, job.run_file, checkout, claims / "commit.lock", message_prefix)
            done.append(job.name)
            log(f"committed {job.name} ({job.out})")
        else:
            shutil.rmtree(claim)  # the next start of the queue tries it again
            log(f"FAILED {job.name} ({job.out}): exit code {code}, see {claims / f'{job.out}__{job.name}.log'}")
    return done


def main(argv: list[str] | None = None) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", type=pathlib.Path, required=True, help="the job file")
    parser.add_argument("--commit-to", type=pathlib.Path, required=True,
                        help="the git checkout that receives the run files, one commit each")
    parser.add_argument("--claims", type=pathlib.Path, default=None,
                        help="the workers' shared claims folder (default: <jobs file>.claims)")
    parser.add_argument("--message-prefix", default="", help="put before each commit message")
    args = parser.parse_args(argv)
    jobs = read_jobs(args.jobs)  # a bad line is refused before any run starts
    checkout = args.commit_to.resolve()
    if not (checkout / ".git").exists():
        raise ValueError(f"--commit-to {checkout} is not a git checkout (it has no .git)")
    if checkout == pathlib.Path.cwd().resolve():
        raise ValueError("--commit-to is this checkout: run the queue from a frozen worktree and commit to another one")
    claims = args.claims or args.jobs.with_name(args.jobs.name + ".claims")
    return work(jobs, checkout, claims, message_prefix=args.message_prefix)


if __name__ == "__main__":
    main()
