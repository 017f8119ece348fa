"""Atomic writes: a half-written file is never left behind as if whole."""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import GablError


def _existing_ancestor(path: Path) -> Path:
    """The nearest of `path` and its parents that exists (a relative path ends at '.')."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _refuse_file_ancestor(folder: Path) -> None:
    """GablError when what would be `folder`, or one of the folders above it, is a file."""
    base = _existing_ancestor(folder)
    if base.exists() and not base.is_dir():
        raise GablError(f"cannot write under {folder}: {base} is a file, not a folder",
                        "choose an output location inside a folder")


def check_writable(path: str | os.PathLike) -> None:
    """GablError unless a file can be created beside `path` (its folder made if missing): checked before
    minutes of work, not after."""
    path = Path(path)
    _refuse_file_ancestor(path.parent)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=path.parent, prefix=".probe-", delete=True)
        probe.close()
    except OSError as e:
        raise GablError(f"cannot write to {path.parent} ({e.strerror})",
                        "choose a writable output location") from None


def check_folder_writable(path: str | os.PathLike, what: str = "--out") -> None:
    """GablError unless `path` is a folder, or could be made one, that files can be written in. Unlike
    check_writable it makes nothing: a command refused later leaves no empty folder behind."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise GablError(f"{what} {path} is a file", f"pass a folder (it is created if missing), or choose another {what}")
    _refuse_file_ancestor(path)
    base = _existing_ancestor(path)
    try:
        tempfile.NamedTemporaryFile(dir=base, prefix=".probe-", delete=True).close()
    except OSError as e:
        raise GablError(f"cannot write to {path} ({base}: {e.strerror})",
                        f"choose a writable {what} location") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary sibling of `path` (file or folder) to write; rename it over `path` on success.

    On any exception the temporary is removed and `path` is untouched.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise GablError(f"{path} exists", "pass --overwrite to replace it, or choose another --out")
    check_writable(path)
    tmp = path.parent / f".{path.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
    try:
        yield tmp
        if path.exists() and path.is_dir() != tmp.is_dir():
            raise GablError(f"{path} is a {'folder' if path.is_dir() else 'file'}, and what was written is not",
                            "choose another --out")
        if path.is_dir():   # a folder cannot be renamed over another: move the old one aside first
            old = path.parent / f".{path.name}.old-{os.getpid()}"
            os.replace(path, old)
            try:
                os.replace(tmp, path)
            except BaseException:
                os.replace(old, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
        raise
