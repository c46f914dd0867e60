"""Safe file output: files are written whole or not at all, and never overwritten silently.

Every writer in the package goes through :func:`atomic_write_bytes` (a temporary file in the
target folder, then ``os.replace``), and refuses an existing target unless
``overwrite=True``.  Arrays are loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "check_target", "json_ready", "save_npz",
           "load_npz", "FileFormatError"]


class FileFormatError(ValueError):
    """A file is not of the expected format (wrong kind, version, keys or shapes)."""


_HOW = "overwrite=True (or --force)"


def _exists(name, how: str = _HOW) -> str:
    return f"{name} exists; pass {how} to replace it"


def check_target(path, overwrite: bool, what: str = "", how: str = _HOW) -> Path:
    """``path`` as a Path if a file may be written there: IsADirectoryError if it is a folder,
    FileExistsError if it exists and ``overwrite`` is false (naming ``how`` to allow it),
    FileNotFoundError if its folder does not exist, NotADirectoryError if that "folder" is a
    file.  ``what`` names the file in the messages (e.g. ``"figure"``); a command checks its
    outputs with it before any long work."""
    path = Path(path)
    name = f"{what} {path}" if what else str(path)
    if path.is_dir():  # first: no --force could make a folder a file
        raise IsADirectoryError(f"{name} is a directory")
    if path.exists() and not overwrite:
        raise FileExistsError(_exists(name, how))
    if not path.parent.is_dir():
        where = f"folder {path.parent}{f' for the {what}' if what else ''}"
        if path.parent.exists():
            raise NotADirectoryError(f"{where} is a file, not a folder")
        raise FileNotFoundError(f"{where} does not exist")
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The process's file-creation mask at import: the files written get the mode a plain
#: ``open(path, "w")`` would give them (``mkstemp`` alone makes them private, 0600).
_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + rename).  Without ``overwrite``
    the temporary file is hard-linked to ``path``, which fails if ``path`` exists, so a file
    that appears meanwhile is never replaced (where the file system has no hard links, the
    existence check and the rename are two steps)."""
    path = check_target(path, overwrite)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    exists = _exists(path)  # the race's message is the check's
    try:
        with os.fdopen(fd, "wb") as fh:
            if hasattr(os, "fchmod"):  # POSIX
                os.fchmod(fh.fileno(), _FILE_MODE)
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(exists) from None
            except OSError:  # no hard links on this file system
                if path.exists():
                    raise FileExistsError(exists) from None
                os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_write_text(path, text: str, *, overwrite: bool = False) -> Path:
    """Write UTF-8 text atomically; see :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def json_ready(obj):
    """A copy of ``obj`` that strict JSON can hold: numpy arrays and scalars to Python,
    NaN and infinities to None, paths to str, dict keys to str, tuples to lists."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_json(path, obj, *, overwrite: bool = False) -> Path:
    """Write ``json_ready(obj)`` as indented, key-sorted strict JSON, atomically; see
    :func:`atomic_write_bytes`."""
    text = json.dumps(json_ready(obj), indent=1, sort_keys=True, allow_nan=False) + "\n"
    return atomic_write_text(path, text, overwrite=overwrite)


# the header entries save_npz writes, and numpy.savez_compressed's own keyword parameters (an
# array named "allow_pickle" would be taken as that flag and silently not saved)
_RESERVED_NPZ_NAMES = frozenset({"format", "version", "metadata", "file", "allow_pickle"})


def save_npz(path, kind: str, version: int, arrays: dict, metadata: dict, *, overwrite: bool = False) -> Path:
    """Save ``arrays`` with a format tag and JSON metadata to an ``.npz`` (no pickle)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: the file name must end in .npz")
    clash = sorted(str(k) for k in arrays if not isinstance(k, str) or k in _RESERVED_NPZ_NAMES)
    if clash:
        raise ValueError(f"{path}: array name(s) {clash} are reserved or not strings (the file's own entries "
                         f"and numpy.savez's parameters: {sorted(_RESERVED_NPZ_NAMES)})")
    buf = io.BytesIO()
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in payload.items():
        if v.dtype == object:
            raise TypeError(f"array {k!r} has dtype object, which would need pickle")
    np.savez_compressed(buf, format=np.array(kind), version=np.array(int(version)),
                        metadata=np.array(json.dumps(metadata, sort_keys=True, default=_json_default)), **payload)
    return atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON-serializable")


def load_npz(path, kind: str, max_version: int, required: tuple) -> tuple[dict, dict, int]:
    """Load an ``.npz`` written by :func:`save_npz`; returns (arrays, metadata, version).

    Raises FileNotFoundError for a missing file and :class:`FileFormatError` naming the
    problem for anything else (not an npz, another kind, a newer version, missing keys).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"file not found: {path}")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        raise FileFormatError(f"{path}: not an .npz file (it does not start with a zip header)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError (pickled content), OSError ...
        raise FileFormatError(f"{path}: not a readable .npz file ({type(exc).__name__}: {exc})") from exc
    found = str(data.get("format", np.array("<none>")))
    if found != kind:
        raise FileFormatError(f"{path}: expected a {kind!r} file, found format {found!r}")
    version = int(data.get("version", np.array(-1)))
    if not 1 <= version <= max_version:
        raise FileFormatError(f"{path}: {kind} format version {version} is not supported (<= {max_version})")
    missing = [k for k in required if k not in data]
    if missing:
        raise FileFormatError(f"{path}: missing arrays {missing}")
    try:
        metadata = json.loads(str(data.get("metadata", np.array("{}"))))
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}: metadata is not valid JSON ({exc})") from exc
    arrays = {k: v for k, v in data.items() if k not in ("format", "version", "metadata")}
    return arrays, metadata, version
