"""Atomic publication: every output is built aside and renamed into place.

A reader of a published path sees the old file (or folder) or the new one, never a mix, and an
interrupted or failed write leaves the old one intact. Every writer of the library goes through
:func:`replace_file` (one file) or :func:`publish_folder` (a folder built whole, such as a capture).
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import InputError


def temporary_sibling(path: Path) -> Path:
    """A unique hidden path beside ``path`` with the same extension (so writers pick the format)."""
    return path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")


@contextmanager
def replace_file(path: str | os.PathLike, what: str = "file") -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` to write; rename it over ``path`` if the block succeeds.

    The temporary file is removed whatever happens; an ``OSError`` becomes an :class:`InputError`
    naming ``path`` and ``what`` was being written.
    """
    path = Path(path)
    tmp = temporary_sibling(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"{path}: cannot write {what} ({exc.strerror or exc})") from exc
    finally:
        _remove(tmp)


def _remove(tmp: Path) -> None:
    """Delete a leftover temporary file; a folder that refuses (read-only) keeps the error that matters."""
    try:
        tmp.unlink(missing_ok=True)
    except OSError:
        pass  # e.g. EROFS: nothing was written there, and the write's own error is being raised


def copy_file(src: Path, dst: Path, what: str = "file") -> Path:
    """Copy ``src`` to ``dst`` atomically; return ``dst``."""
    with replace_file(dst, what) as tmp:
        shutil.copyfile(src, tmp)
    return dst


def temporary_folder(target: Path) -> Path:
    """Create and return a unique hidden folder beside ``target`` to build a folder in."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex[:12]}.tmp")
    tmp.mkdir()
    return tmp


def publish_folder(built: Path, target: Path) -> None:
    """Rename ``built`` to ``target``; an existing target is renamed aside first and deleted only afterwards."""
    aside = None
    if target.exists():
        aside = target.with_name(f".{target.name}.{uuid.uuid4().hex[:12]}.old")
        os.replace(target, aside)
    try:
        os.replace(built, target)
    except BaseException:
        if aside is not None:
            os.replace(aside, target)
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)
