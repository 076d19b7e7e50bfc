"""
The checks of a file given to ``EPR.load``: an SB3 zip archive, undamaged, saved by EPR, with every member that
loading reads (:func:`check_epr_file`), so that a wrong file gets a clear message before anything is rebuilt.
"""

import io
import json
import pathlib
import zipfile
import zlib
from typing import Any


def _policy_module(data: dict[str, Any]) -> str:
    policy_class = data.get("policy_class")
    return policy_class.get("__module__", "?") if isinstance(policy_class, dict) else "?"


# The files of an EPR archive besides "data" (saved by _get_torch_save_params), and the integer fields of "data"
_REQUIRED_ARCHIVE_FILES = ("policy.pth", "actor.optimizer.pth", "policy.critic_optimizer.pth", "policy.model_optimizer.pth")
_INTEGER_FIELDS = ("history_length", "embedding_dim", "n_random_features", "n_extra_negatives", "representation_updates")


def _read_archive(archive: zipfile.ZipFile, what: Any) -> dict[str, Any]:
    """The ``data`` of an SB3 archive, after checking every member's CRC (a damaged file is named)."""
    damaged = archive.testzip()
    if damaged is not None:
        raise ValueError(f"{what} is damaged: its member {damaged!r} fails its CRC check (the file was corrupted)")
    data = json.loads(archive.read("data"))
    if not isinstance(data, dict):
        raise ValueError(f"{what}: its 'data' member is not a JSON object")
    data["__archive_files__"] = archive.namelist()
    return data


def check_epr_file(path: str | pathlib.Path | io.BufferedIOBase) -> set[str]:
    """
    Raise a clear error if ``path`` is not a model saved by EPR (before SB3 tries to rebuild it).

    :return: the names of the attributes its ``data`` holds
    """
    what = path if isinstance(path, str | pathlib.Path) else "the given stream"
    try:
        if isinstance(path, str | pathlib.Path):
            if str(path) == "":
                raise ValueError(f"path must name a saved model (e.g. 'model.zip'), got {path!r}")
            candidate = pathlib.Path(path)
            if not candidate.exists() and candidate.with_suffix(".zip").exists():
                candidate = candidate.with_suffix(".zip")
            if not candidate.exists():
                raise FileNotFoundError(f"No EPR model at {path} (nor {path}.zip)")
            with zipfile.ZipFile(candidate) as archive:
                data = _read_archive(archive, what)
        else:
            start = path.tell()
            with zipfile.ZipFile(path) as archive:  # type: ignore[arg-type]
                data = _read_archive(archive, what)
            path.seek(start)
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError, zlib.error, EOFError) as error:
        raise ValueError(f"{what} is not a model saved by EPR.save() (not an SB3 zip archive: {error})") from error
    missing_fields = [name for name in ("history_length", "n_random_features", "embedding_dim") if name not in data]
    if missing_fields:  # EPR's own attributes, saved by every EPR model (whatever its EPRPolicy subclass)
        raise ValueError(
            f"{what} is an SB3 archive but not an EPR model: its data has no {', '.join(missing_fields)} (its policy "
            f"comes from {_policy_module(data)!r}). Load it with the algorithm class that saved it."
        )
    for field in _INTEGER_FIELDS:
        if field in data and (isinstance(data[field], bool) or not isinstance(data[field], int)):
            raise ValueError(f"{what}: the field {field!r} of its 'data' must be an integer, got {data[field]!r}")
    missing = [name for name in _REQUIRED_ARCHIVE_FILES if name not in data["__archive_files__"]]
    if missing:
        raise ValueError(
            f"{what} lacks {missing} (the parameters and optimizer states of the policy): it is incomplete"
        )
    return set(data) - {"__archive_files__"}
