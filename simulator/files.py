"""Files in and out: the TOML and JSON files users hand over, and every file the project writes.

Reading: a malformed or non-UTF-8 file is one `RimrError` line naming the file.

Locking: `exclusive_lock(path)` holds a run's lock file (one generate part, one training run
folder) and removes it when the run ends; the OS drops the lock of a killed process.

Writing: `atomic_file(path)` yields a temporary path beside `path` (`<name>.<pid>.tmp`, same folder,
so the rename cannot cross file systems); when the block ends normally the temporary replaces `path`
in one rename, and when it raises (Ctrl-C included) the temporary is removed. `atomic_folder(path)`
does the same for a whole folder. A reader therefore sees the old file or the new one, never half a
file; a process killed outright (SIGKILL) can leave a `*.tmp`, which its next run removes where it
knows the names (generate does).
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Iterator

from .errors import RimrError


def read_toml(path: str | Path, error: type[RimrError] = RimrError) -> dict[str, Any]:
    """Parse a TOML file; a malformed or non-UTF-8 file raises `error` naming the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None


def read_json(path: str | Path, error: type[RimrError] = RimrError) -> Any:
    """Parse a JSON file; a malformed or non-UTF-8 file raises `error` naming the file."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None


def temporary_name(path: str | Path) -> Path:
    """The temporary that `atomic_file` writes for `path` in this process."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; it replaces `path` if the block succeeds, else it is removed."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str) -> Path:
    """Write a text file (UTF-8) atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write a binary file atomically."""
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_json(path: str | Path, data: Any, **dumps: Any) -> Path:
    """Write `json.dumps(data, **dumps)` and a final newline atomically."""
    return write_text(path, json.dumps(data, **dumps) + "\n")


@contextlib.contextmanager
def atomic_folder(path: str | Path, *, replace: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder beside `path`; on success it becomes `path`, else it is removed.

    An existing `path` is an error unless `replace`, which removes it just before the rename (the
    old folder is kept if the block fails)."""
    path = Path(path)
    if path.exists() and not replace:
        raise RimrError(f"{path}: already exists")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_output_folder(path: str | Path, refusal: str, *, overwrite: bool = False):
    """`atomic_folder` for a command's output folder: a file or a non-empty folder at `path` is
    refused at once (RimrError "path: refusal") unless `overwrite`; an empty one is replaced."""
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())) and not overwrite:
        raise RimrError(f"{path}: {refusal}")
    return atomic_folder(path, replace=path.exists())


def check_folder_path(path: str | Path, what: str = "folder") -> None:
    """Refuse a path that cannot be (or become) a folder: it is a file, or a parent of it is (a
    RimrError naming both, instead of NotADirectoryError from deep inside a writer)."""
    path = Path(path)
    for parent in [path, *path.parents]:
        if parent.exists():
            if not parent.is_dir():
                where = "is" if parent == path else f"{parent} is"
                raise RimrError(f"{path}: {where} a file, not a {what}")
            return


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@contextlib.contextmanager
def exclusive_lock(path: str | Path, busy: str) -> Iterator[None]:
    """Hold an exclusive lock on the file `path` (created) while the block runs; another process
    holding it is a RimrError with the message `busy`. The file is removed when the block ends; a
    killed holder leaves it, and the OS has dropped its lock, so the next run takes it over."""
    path = Path(path)
    while True:
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RimrError(busy) from None
        try:  # a holder that finished removes the file; then lock the file that is there now
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(fd)
    try:
        yield
    finally:
        try:
            path.unlink(missing_ok=True)  # while still holding the lock: no one can hold this file
        finally:
            os.close(fd)
