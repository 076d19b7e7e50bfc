"""
Writing a file atomically: into a temporary file next to it, flushed to disk, then moved onto the final path, so
that a failed or killed save never destroys the file that was there (:func:`atomic_write`).
"""

import errno
import io
import os
import pathlib
import re
import stat
import uuid
from collections.abc import Callable


def _temporary_name(final: pathlib.Path) -> str:
    """The name of a temporary file for ``final``: hidden, with the writer's pid (to tell stale ones apart)."""
    return f".{final.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"


def _remove_stale_temporaries(final: pathlib.Path) -> None:
    """
    Remove the temporary files that saves of ``final`` left behind when they were killed: those whose writer no
    longer runs. A save in progress (in another process, or in a thread of this one) is left alone.
    """
    pattern = re.compile(rf"^\.{re.escape(final.name)}\.(\d+)\.[0-9a-f]{{32}}\.tmp$")
    try:
        candidates = list(final.parent.iterdir())
    except OSError:
        return
    for candidate in candidates:
        match = pattern.match(candidate.name)
        if match is None or int(match.group(1)) == os.getpid():
            continue
        try:
            os.kill(int(match.group(1)), 0)
            continue  # its writer still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue  # a running process of another user
        candidate.unlink(missing_ok=True)


def atomic_write(
    path: str | pathlib.Path | io.BufferedIOBase,
    suffix: str | None,
    write: Callable[[pathlib.Path | io.BufferedIOBase], None],
) -> None:
    """
    Run ``write`` on a temporary file next to ``path`` (SB3's naming: ``.<suffix>`` added when the path has none
    and ``suffix`` is given),
    flush it to disk, then ``os.replace`` it onto the final path. On any error the temporary file is removed and the
    file at ``path``, if any, is left as it was. Streams are written directly.

    As SB3's plain write would: a symbolic link at ``path`` is written through (its target is replaced), and a file
    that this process may not write raises a ``PermissionError``. Temporary files left by killed saves of the same
    path are removed.
    """
    if not isinstance(path, str | pathlib.Path):
        write(path)
        return
    if str(path) == "":
        raise ValueError(f"path must name a file to save to (e.g. 'model.zip'), got {path!r}")
    final = pathlib.Path(path)
    if final.suffix == "" and suffix:
        final = final.with_name(f"{final.name}.{suffix}")
    if final.is_symlink():
        final = pathlib.Path(os.path.realpath(final))  # write through the link, as open() would
    if final.is_dir():
        raise IsADirectoryError(f"Cannot save to {final}: it is a folder")
    if final.exists() and not os.access(final, os.W_OK):
        raise PermissionError(errno.EACCES, f"Cannot save to {final}: the file is not writable (as SB3's save)", str(final))
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(final)
    temporary = final.with_name(_temporary_name(final))
    try:
        write(temporary)
        with open(temporary, "rb+") as written:
            os.fsync(written.fileno())
        if final.exists():
            os.chmod(temporary, stat.S_IMODE(final.stat().st_mode))
        os.replace(temporary, final)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
