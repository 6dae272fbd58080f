"""Atomic publication: every output is built aside, checked, and renamed into place.

A reader of a published path sees the old file (or set of files) or the new one, never a mix, and
an interrupted, killed or failed run (full disk, read-only folder) leaves the old output intact
(docs/design.md sections 6.4 and 6.5). The writers of the library go through:

- :class:`OutputSet`: several files published together (a material layer and its textures, a
  bake, a rendered frame): staged in a hidden folder on the target's file system, each write
  checked, then renamed into place in an order that keeps the old set or the new one whole:
  content-addressed files first (new names nobody refers to yet), then the files that refer to
  them (the layer) last;
- :func:`replace_file`: one file;
- :func:`publish_folder`: a folder built whole (a capture), exchanged with the old one.

Every rename, write and fsync goes through the module functions :func:`rename`, :func:`_fsync`
(and the writers' own checked writes), so tests can inject failures at each of them.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import hashlib
import os
import shutil
import stat
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import InputError

#: Prefix of the staging folders of :class:`OutputSet`; a later run removes those of dead runs.
STAGING_PREFIX = ".subedit-staging."
#: Lock file inside a staging folder, held (``flock``) by the run that owns it.
_OWNER_LOCK = ".owner.lock"
#: Hex digits of a content-addressed file's digest (48 bits: collisions are not a practical concern
#: among the few versions of one texture that live beside each other).
DIGEST_DIGITS = 12
#: Bytes read at a time when hashing a file (:func:`file_digest`).
CHUNK = 1 << 20


def rename(src: Path, dst: Path) -> None:
    """``os.replace``: the one rename of every publication, here and in the bake (tests wrap it to inject
    failures and kills)."""
    os.replace(src, dst)


def _fsync(path: Path) -> None:
    """Flush a file's (or folder's) data to disk, so a crash after the rename cannot leave it empty."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def temporary_sibling(path: Path) -> Path:
    """A unique hidden path beside ``path`` with the same extension (so writers pick the format)."""
    return path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")


def check_written(path: Path, what: str, size: int | None = None, shown: Path | None = None,
                  sync: bool = True) -> int:
    """Check a file just written: it exists, is not empty, has ``size`` bytes when given, and is on disk
    (``sync`` False: a caller whose writer already synced it checks the size alone).

    Returns its size. A writer that cannot report its own failures (a C++ library that ignores a
    failed ``close`` on a full disk) still leaves a short or empty file, which this refuses. Errors
    name ``shown`` (the file being published) when given, else ``path``.
    """
    shown = shown or path
    try:
        actual = path.stat().st_size
        if sync:
            _fsync(path)
    except OSError as exc:
        raise InputError(f"{shown}: cannot write {what} ({_why(exc)})") from exc
    if actual == 0 or (size is not None and actual != size):
        expected = f"{size} bytes expected" if size is not None else "empty"
        raise InputError(f"{shown}: cannot write {what} (only {actual} bytes written, {expected}: "
                         "is the disk full?)")
    return actual


def write_bytes(path: Path, data: bytes, what: str = "file") -> Path:
    """Write ``data`` to ``path``, checking the write, the close and the size on disk."""
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError as exc:
        raise InputError(f"{path}: cannot write {what} ({_why(exc)})") from exc
    check_written(path, what, len(data))
    return path


@contextmanager
def replace_file(path: str | os.PathLike, what: str = "file") -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` to write; check it and rename it over ``path`` if the block succeeds.

    The temporary file is removed whatever happens; an ``OSError`` becomes an :class:`InputError`
    naming ``path`` and ``what`` was being written.
    """
    path = Path(path)
    tmp = temporary_sibling(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        check_written(tmp, what, shown=path)
        rename(tmp, path)
    except OSError as exc:
        raise InputError(f"{path}: cannot write {what} ({_why(exc)})") from exc
    finally:
        _remove(tmp)


@contextmanager
def replace_files(paths: list[str | os.PathLike], what: str = "file", sync: bool = True) -> Iterator[list[Path]]:
    """Yield a temporary sibling of each of ``paths`` to write; if the block succeeds, check every one,
    then rename them over ``paths`` one after the other, in order.

    A set of independent files (a frame's ``-o a.exr -o b.png``, possibly in different folders) has
    no one name to switch, so the guarantee is the strongest that separate renames give: nothing is
    renamed until every file is written, closed, checked and on disk, so a failure (a full disk, an
    error in any writer) publishes none of them; the renames then follow back to back, with no
    write between them, and each file is whole (old or new). Only a kill inside that run of renames
    leaves some files new and the rest old; the render key in each file's header tells them apart
    (docs/design.md section 6.5). The temporaries are removed whatever happens. ``sync`` False: the
    block's writers put each file on disk themselves (:func:`check_written`), so only sizes are checked.
    """
    paths = [Path(p) for p in paths]
    seen = set()
    for path in paths:
        if path.absolute() in seen:
            raise InputError(f"{path}: written twice in one {what}")
        seen.add(path.absolute())
    tmps = [temporary_sibling(p) for p in paths]
    current = paths[0] if paths else None
    try:
        for path in paths:
            current = path
            path.parent.mkdir(parents=True, exist_ok=True)
        yield tmps
        for tmp, path in zip(tmps, paths, strict=True):
            current = path
            check_written(tmp, what, shown=path, sync=sync)
        for tmp, path in zip(tmps, paths, strict=True):
            current = path
            rename(tmp, path)
    except OSError as exc:
        raise InputError(f"{current}: cannot write {what} ({_why(exc)})") from exc
    finally:
        for tmp in tmps:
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
        check_written(tmp, what, src.stat().st_size)
    return dst


# --------------------------------------------------------------------------- bounded reads


def regular_file(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` if it is a regular file (after links); a FIFO, device or folder is refused by name."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({_why(exc)})") from exc
    if not stat.S_ISREG(mode):
        raise InputError(f"{path}: {what} is not a regular file")
    return path


def file_digest(path: str | os.PathLike, what: str = "file", max_bytes: int | None = None) -> str:
    """BLAKE2b (256 bits) of a regular file, read in chunks (never whole), up to ``max_bytes`` if given.

    BLAKE2b rather than SHA-256: twice as fast on CPUs without SHA extensions (477 against 229 MB/s
    on the 2-core development machine), and a content-addressed 78 MB shape texture is hashed on
    every publication."""
    path = regular_file(path, what)
    digest = hashlib.blake2b(digest_size=32)
    try:
        with open(path, "rb") as f:
            read = 0
            while chunk := f.read(CHUNK):
                read += len(chunk)
                if max_bytes is not None and read > max_bytes:
                    raise InputError(f"{path}: {what} is larger than {max_bytes} bytes")
                digest.update(chunk)
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({_why(exc)})") from exc
    return digest.hexdigest()


def content_name(path: Path, digest: str) -> str:
    """``NAME.DIGEST.EXT``: the file name of ``path`` with the first digits of its content's hash."""
    return f"{path.stem}.{digest[:DIGEST_DIGITS]}{path.suffix}"


def content_glob(name: str) -> str:
    """The glob matching every content-addressed version of the file name ``name`` (:func:`content_name`)."""
    path = Path(name)
    return f"{glob_escape(path.stem)}.{'[0-9a-f]' * DIGEST_DIGITS}{glob_escape(path.suffix)}"


# --------------------------------------------------------------------------- output sets


def _try_lock(path: Path) -> int | None:
    """An exclusive ``flock`` on ``path`` without waiting: the descriptor, or None if another process holds it."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


#: A staging folder without its owner lock this many seconds old is a dead run's (a live run locks
#: its folder right after creating it).
_UNLOCKED_GRACE_S = 60.0


def _is_stale(folder: Path) -> bool:
    """Whether the staging folder's run is dead: its owner lock is free, or it never took one."""
    lock = folder / _OWNER_LOCK
    if not lock.exists():
        try:
            return time.time() - folder.stat().st_mtime > _UNLOCKED_GRACE_S
        except OSError:
            return False
    fd = _try_lock(lock)
    if fd is None:
        return False
    os.close(fd)  # free: nobody holds it (closing drops our lock before the folder is removed)
    return True


def remove_stale_staging(folder: Path, pattern: str = f"{STAGING_PREFIX}*") -> list[Path]:
    """Delete the staging folders in ``folder`` (matching ``pattern``) whose run has died; return them."""
    removed = []
    try:
        entries = [p for p in folder.glob(pattern) if p.is_dir() and not p.is_symlink()]
    except OSError:
        return removed
    for entry in entries:
        if _is_stale(entry):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


class OutputSet:
    """Files published together under ``root``: built aside, checked, then renamed into place.

    Use as a context manager::

        with OutputSet(layer.parent, "material layer") as out:
            albedo = out.stage("textures/Wax_albedo.exr", content_addressed=True)
            textures.write_rgb(albedo.staged, ...)        # written in the staging folder
            layer_file = out.stage("wax.usda")            # published last
            ...  # author assets as out.published_name(albedo), relative to the layer
        # here: every file checked and renamed, textures first, the layer last

    Files staged with ``content_addressed=True`` are published as ``NAME.DIGEST.EXT`` (their
    content's hash), so a new version never replaces the file an old layer points at; the others
    replace their targets in the order staged, after all content-addressed files. A failure or an
    exception inside the block publishes nothing and removes the staging folder; a killed run's
    staging folder is removed by the next :class:`OutputSet` in the same folder.
    """

    def __init__(self, root: str | os.PathLike, what: str) -> None:
        self.root = Path(root)
        self.what = what
        self.staging: Path | None = None
        self._lock: int | None = None
        self._files: list[StagedFile] = []
        self.published: list[Path] = []

    def __enter__(self) -> OutputSet:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            remove_stale_staging(self.root)
            self.staging = self.root / f"{STAGING_PREFIX}{uuid.uuid4().hex[:12]}"
            self.staging.mkdir()
            self._lock = _try_lock(self.staging / _OWNER_LOCK)
        except OSError as exc:
            self._discard()
            raise InputError(f"{self.root}: cannot write {self.what} ({_why(exc)})") from exc
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self.publish()
        except OSError as err:
            raise InputError(self._shown(f"{err.filename or self.root}: cannot write {self.what} ({_why(err)})")
                             ) from err
        except InputError as err:
            raise InputError(self._shown(str(err))) from err
        finally:
            self._discard()
        if isinstance(exc, OSError):
            raise InputError(self._shown(f"{exc.filename or self.root}: cannot write {self.what} ({_why(exc)})")
                             ) from exc
        if isinstance(exc, InputError) and self.staging is not None and str(self.staging) in str(exc):
            raise InputError(self._shown(str(exc))) from exc
        return False

    def _shown(self, message: str) -> str:
        """``message`` naming the files being published instead of their staged copies."""
        for entry in self._files:
            message = message.replace(str(entry.staged), str(entry.final))
        return message.replace(str(self.staging), str(self.root)) if self.staging is not None else message

    def stage(self, target: str | os.PathLike, content_addressed: bool = False, what: str | None = None
              ) -> StagedFile:
        """Reserve ``target`` (relative to ``root``, or absolute inside it) and return where to write it."""
        if self.staging is None:
            raise RuntimeError("OutputSet.stage outside its with block")
        target = Path(target)
        staged = self.staging / f"{len(self._files):03d}{target.suffix}"
        return self.add(staged, target, content_addressed, what)

    def add(self, staged: str | os.PathLike, target: str | os.PathLike, content_addressed: bool = False,
            what: str | None = None) -> StagedFile:
        """Publish ``staged`` (a file a writer put in the staging folder) at ``target`` (relative to ``root``)."""
        staged, target = Path(staged), Path(target)
        if self.staging is None or staged.parent != self.staging:
            raise RuntimeError(f"{staged}: not in this output set's staging folder")
        final = target if target.is_absolute() else self.root / target
        if any(e.final == final for e in self._files):
            raise InputError(f"{final}: written twice in one {self.what}")
        entry = StagedFile(staged, final, content_addressed, what or self.what)
        self._files.append(entry)
        return entry

    def published_path(self, entry: StagedFile) -> Path:
        """Where ``entry`` will be published: content-addressed files are hashed (so write them first)."""
        if entry.content_addressed and entry.digest is None:
            check_written(entry.staged, entry.what)
            entry.digest = file_digest(entry.staged, entry.what)
        return entry.path

    def publish(self) -> list[Path]:
        """Check every staged file, then rename them into place: content-addressed first, the rest in order."""
        for entry in self._files:
            check_written(entry.staged, entry.what)
            self.published_path(entry)
        order = [e for e in self._files if e.content_addressed] + [e for e in self._files if not e.content_addressed]
        folders = set()
        for entry in order:
            entry.path.parent.mkdir(parents=True, exist_ok=True)
            folders.add(entry.path.parent)
        for folder in folders:
            _fsync(folder)
        created = []  # content-addressed files this run added: removed again if a later rename fails
        try:
            for entry in order:
                if entry.content_addressed and not entry.path.exists():
                    created.append(entry.path)
                rename(entry.staged, entry.path)
                self.published.append(entry.path)
        except BaseException:
            for path in created:
                if path in self.published:
                    _remove(path)
            raise
        for folder in folders:
            _fsync(folder)  # the renames themselves on disk
        return self.published

    def _discard(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None


class StagedFile:
    """A file of an :class:`OutputSet`: where to write it (``staged``) and where it goes (``path``)."""

    def __init__(self, staged: Path, final: Path, content_addressed: bool, what: str) -> None:
        self.staged = staged
        self.final = final
        self.content_addressed = content_addressed
        self.what = what
        self.digest: str | None = None

    @property
    def path(self) -> Path:
        """The published path (``NAME.DIGEST.EXT`` once hashed, for a content-addressed file)."""
        if self.content_addressed and self.digest is not None:
            return self.final.with_name(content_name(self.final, self.digest))
        return self.final


def remove_unreferenced(folder: Path, pattern: str, keep: set[Path]) -> list[Path]:
    """Delete the files in ``folder`` matching the glob ``pattern`` that are not in ``keep`` (old versions)."""
    keep = {p.resolve() for p in keep}
    removed = []
    for path in folder.glob(pattern):
        if path.is_file() and path.resolve() not in keep:
            try:
                path.unlink()
                removed.append(path)
            except OSError:
                pass  # an old version left behind costs disk space, not correctness
    return removed


# --------------------------------------------------------------------------- locks


def lock_path(path: Path) -> Path:
    """The lock file of ``path``: ``.NAME.lock`` beside it (left in place: deleting a lock file races)."""
    return path.with_name(f".{path.name}.lock")


@contextmanager
def locked(paths: list[Path], what: str = "layer", timeout: float = 600.0) -> Iterator[None]:
    """Hold an exclusive ``flock`` on the lock file of each of ``paths`` (in sorted order, so two runs
    cannot deadlock) for the block; waits up to ``timeout`` seconds for another run to finish."""
    fds: list[int] = []
    try:
        for path in sorted({Path(p).resolve() for p in paths}):
            try:
                fd = os.open(lock_path(path), os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise InputError(f"{path}: cannot lock {what} ({_why(exc)})") from exc
            fds.append(fd)
            deadline = time.monotonic() + timeout
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise InputError(f"{path}: {what} is locked by another run (waited {timeout:g} s)") from None
                    time.sleep(0.02)
        yield
    finally:
        for fd in fds:
            os.close(fd)


# --------------------------------------------------------------------------- folders


#: Descriptors of the owner locks of the folders :func:`temporary_folder` made, until published or discarded.
_held: dict[Path, int] = {}


def temporary_folder(target: Path) -> Path:
    """Create and return a unique hidden folder beside ``target`` to build a folder in.

    The folder holds an owner lock (``flock``) while this process builds it; folders of dead runs
    for the same target, and old folders a killed :func:`publish_folder` left aside, are removed first.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(target.parent, f".{glob_escape(target.name)}.*.tmp")
    olds = sorted(target.parent.glob(f".{glob_escape(target.name)}.*.old"), key=lambda p: p.stat().st_mtime)
    if olds and not target.exists():
        rename(olds.pop(), target)  # a run killed between its two renames: the old folder goes back
    for old in olds:
        shutil.rmtree(old, ignore_errors=True)
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex[:12]}.tmp")
    tmp.mkdir()
    fd = _try_lock(tmp / _OWNER_LOCK)
    if fd is not None:
        _held[tmp] = fd
    return tmp


def glob_escape(name: str) -> str:
    """``name`` with glob's special characters quoted."""
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def discard_folder(built: Path) -> None:
    """Remove a folder :func:`temporary_folder` made, and release its lock."""
    shutil.rmtree(built, ignore_errors=True)
    _release(built)


def _release(built: Path) -> None:
    fd = _held.pop(built, None)
    if fd is not None:
        os.close(fd)


_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False  # the file system cannot exchange: fall back to two renames
    raise OSError(err, os.strerror(err), str(b))


def publish_folder(built: Path, target: Path) -> None:
    """Put the folder ``built`` at ``target``: exchanged with an existing target in one step where the
    file system can (a reader sees the old folder or the new one), else the old one renamed aside first;
    the old folder is deleted only afterwards."""
    try:
        _publish_folder(built, target)
        # Removed only now: a run killed before the rename leaves a folder whose free lock marks it
        # stale at once (an unlocked one is spared for a grace period).
        (target / _OWNER_LOCK).unlink(missing_ok=True)
    finally:
        _release(built)


def _publish_folder(built: Path, target: Path) -> None:
    if target.exists() and _exchange(built, target):
        shutil.rmtree(built, ignore_errors=True)  # now holds the old folder
        return
    aside = None
    if target.exists():
        aside = target.with_name(f".{target.name}.{uuid.uuid4().hex[:12]}.old")
        rename(target, aside)
    try:
        rename(built, target)
    except BaseException:
        if aside is not None:
            rename(aside, target)
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)
