"""
A guard for SB3's ``SubprocVecEnv`` while an algorithm steps it: a worker that dies raises a clear error instead
of a hang.

Why it is needed: when the env of a ``SubprocVecEnv`` worker raises, the worker process prints the traceback and
exits, and SB3's ``step_wait`` waits on its pipe. With the ``fork`` start method the workers started before it
still hold a copy of that pipe's far end, so no end-of-file ever arrives and ``learn()`` hangs forever (the
other workers keep waiting too); with ``forkserver`` or ``spawn`` it raises a bare ``EOFError``, and then
``close()`` waits for the answers of the dead worker.

How: :func:`watch_subproc_workers` runs a background thread during a block of code (EPR wraps its ``learn()``
in it) that sleeps on the workers' process sentinels. When a worker exits, it stops the other workers, which
closes every copy of the dead worker's pipe: the main thread's blocked ``recv`` returns with an ``EOFError``,
which the guard turns into a :class:`SubprocWorkerError` naming the env index, its exit code and the worker's
exception (printed just above by the worker: a dead process cannot hand its exception object over). The
``SubprocVecEnv`` is then marked closed, so ``close()`` returns at once, and no worker is left running.

It costs nothing per step: no call of the env is wrapped, the env's wrapper chain is not changed (so
``sync_envs_normalization``, ``VecNormalize`` checkpoints and ``isinstance`` checks see the user's env), and SB3
itself is not modified. It reads only public attributes of ``SubprocVecEnv`` (``processes``, ``remotes``,
``waiting``, ``closed``). A worker that hangs without dying is not detected (a slow env is not an error).
"""

import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from stable_baselines3.common.vec_env import SubprocVecEnv, VecEnv, VecEnvWrapper


class SubprocWorkerError(RuntimeError):
    """A worker process of a ``SubprocVecEnv`` died while the algorithm was using it."""


def find_subproc_vec_env(env: VecEnv | None) -> SubprocVecEnv | None:
    """The ``SubprocVecEnv`` under ``env``'s VecEnv wrappers, or None."""
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return env if isinstance(env, SubprocVecEnv) else None


def _describe_exit(exitcode: int | None, name: str) -> str:
    """How a worker process ended, for the message (``name``: the process name that heads its traceback)."""
    if exitcode is None:
        return "it stopped answering"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = str(-exitcode)
        return f"it was killed by signal {name} (out of memory, or killed from outside)"
    return (
        f"it exited with code {exitcode}: its env raised an exception, whose traceback the worker printed above "
        f"(under the heading 'Process {name}:')"
    )


class _WorkerWatcher:
    """The thread that waits for a worker of ``vec_env`` to exit, and then stops the others."""

    def __init__(self, vec_env: SubprocVecEnv):
        self.vec_env = vec_env
        self.dead_index: int | None = None
        self._stop_read, self._stop_write = os.pipe()
        self._thread = threading.Thread(target=self._run, name="sb3_epr-subproc-watcher", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sentinels = {process.sentinel: index for index, process in enumerate(self.vec_env.processes)}
        ready = mp.connection.wait([*sentinels, self._stop_read])
        dead = [sentinels[handle] for handle in ready if handle in sentinels]
        if dead:
            self.dead_index = min(dead)
            self.stop_workers()

    def stop_workers(self) -> None:
        """Terminate every worker still running and wait for them (a second at most each, then kill)."""
        for process in self.vec_env.processes:
            if process.is_alive():
                process.terminate()
        for process in self.vec_env.processes:
            process.join(timeout=1.0)
            if process.is_alive():
                process.kill()
                process.join(timeout=1.0)

    def wait_for_death(self, timeout: float) -> int | None:
        """The index of a dead worker, waiting up to ``timeout`` seconds for one (None if all still run)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.dead_index is not None:
                return self.dead_index
            for index, process in enumerate(self.vec_env.processes):
                if process.exitcode is not None:
                    return index
            time.sleep(0.02)
        return self.dead_index

    def close(self) -> None:
        """Stop the thread (it returns at once when no worker died)."""
        try:
            os.write(self._stop_write, b"x")
        except OSError:  # pragma: no cover
            pass
        self._thread.join(timeout=5.0)
        for fd in (self._stop_read, self._stop_write):
            os.close(fd)

    def shut_down(self) -> None:
        """After a death: stop the other workers and mark the VecEnv closed, so that its ``close()`` returns at once."""
        self.stop_workers()
        for remote in self.vec_env.remotes:
            remote.close()
        self.vec_env.waiting = False
        self.vec_env.closed = True


@contextmanager
def watch_subproc_workers(env: VecEnv | None, grace_s: float = 2.0) -> Iterator[None]:
    """
    Run the body with a guard on the workers of the ``SubprocVecEnv`` under ``env`` (nothing when there is none):
    if a worker dies, the body's blocked or failing call on the VecEnv raises a :class:`SubprocWorkerError` that
    names the env index, and every worker is stopped.

    :param env: the VecEnv the body steps (possibly wrapped, e.g. in ``VecNormalize``)
    :param grace_s: how long to wait, after a pipe error, for the worker's death to show
    """
    vec_env = find_subproc_vec_env(env)
    if vec_env is None or vec_env.closed:
        yield
        return
    watcher = _WorkerWatcher(vec_env)
    try:
        yield
    except (EOFError, OSError) as error:  # a pipe to a dead worker: EOFError, BrokenPipeError, ConnectionResetError
        index = watcher.wait_for_death(grace_s)
        if index is None:
            raise
        raise _worker_error(watcher, index, error) from error
    finally:
        watcher.close()
    if watcher.dead_index is not None:  # died after the body's last call on the env: the env is unusable
        raise _worker_error(watcher, watcher.dead_index, EOFError("no further call"))


def _worker_error(watcher: _WorkerWatcher, index: int, error: BaseException) -> SubprocWorkerError:
    process: Any = watcher.vec_env.processes[index]
    process.join(timeout=1.0)
    watcher.shut_down()
    return SubprocWorkerError(
        f"The SubprocVecEnv worker of env index {index} died: {_describe_exit(process.exitcode, process.name)}. "
        "The other workers "
        f"were stopped and the VecEnv is closed (close() returns at once). To see the exception in this process, "
        f"run the env in a DummyVecEnv, or check it with stable_baselines3.common.env_checker.check_env. "
        f"(The pipe to the worker reported {type(error).__name__}.)"
    )
