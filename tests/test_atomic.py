"""Atomic publication (io.atomic): the old file survives a failed write, and a failure is one InputError."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
from subedit.errors import InputError
from subedit.io import atomic


def test_replace_file_publishes_only_on_success(tmp_path):
    target = tmp_path / "sub" / "out.txt"
    with atomic.replace_file(target, "text") as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"
    with pytest.raises(RuntimeError), atomic.replace_file(target, "text") as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "new" and sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]


def test_unwritable_folder_is_one_input_error(tmp_path, monkeypatch):
    """On a read-only file system even deleting the (absent) temporary file fails with EROFS: the
    user gets the write's own error as an InputError naming the target, not the cleanup's."""
    real_unlink = Path.unlink

    def read_only(self, missing_ok=False):
        if self.name.startswith(".out."):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real_unlink(self, missing_ok)

    monkeypatch.setattr(Path, "unlink", read_only)
    target = tmp_path / "out.txt"
    with pytest.raises(InputError, match=r"out.txt: cannot write text \(Read-only file system\)"):
        with atomic.replace_file(target, "text") as tmp:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp))
    assert not target.exists()
