"""Atomic writes: write to a temporary name in the same folder, then rename.

A reader never sees a half-written file under its final name; an interrupted write
leaves only a ``.tmp-*`` file that the next write (or ``clean_temporaries``) removes.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

# mkstemp/mkdtemp create private (0600/0700) entries; finished files get the permissions
# an ordinary open() would give them, so run folders stay readable on shared lab drives.
_UMASK = os.umask(0)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK
DIR_MODE = 0o777 & ~_UMASK


def _read_umask() -> int:
    mask = os.umask(0o022)   # the only way to read it; done once, at import
    os.umask(mask)
    return mask


_UMASK = _read_umask()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}.", dir=path.parent)
    except OSError as exc:
        _name_path(exc, path.parent)
        raise
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp_path, 0o666 & ~_UMASK)   # mkstemp makes 0600; give the usual file mode
        os.replace(tmp_path, path)
    except BaseException as exc:
        tmp_path.unlink(missing_ok=True)
        _name_path(exc, path)
        raise


FLUSH_INTERVAL_S = 0.05


@contextlib.contextmanager
def flushing(path: str | Path, interval_s: float = FLUSH_INTERVAL_S) -> Iterator[None]:
    """Flush the file ``path`` to disk from a thread while the body writes and checks it
    (an fsync every ``interval_s`` and one when the body ends), so that the fsync of
    ``atomic_path`` before the rename finds little left: the disk writes overlap the work
    instead of following it. An error of a flush is raised after the body."""
    import threading

    fd = os.open(path, os.O_RDONLY)
    done = threading.Event()
    errors: list[OSError] = []

    def flush() -> None:
        try:
            while not done.wait(interval_s):
                os.fsync(fd)
            os.fsync(fd)
        except OSError as exc:
            errors.append(exc)

    thread = threading.Thread(target=flush, name="fusionctl-flush", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        os.close(fd)
    if errors:
        raise errors[0]


def _name_path(exc: BaseException, path: Path, staging: Path | None = None) -> None:
    """Make an OSError name ``path`` (the output the user knows) rather than a temporary, or
    the final place of a file written inside the ``staging`` folder of ``atomic_group``."""
    if not isinstance(exc, OSError):
        return
    name = exc.filename
    if staging is not None and isinstance(name, str) and name.startswith(f"{staging}{os.sep}"):
        exc.filename = str(path / os.path.relpath(name, staging))
    elif name is None or (isinstance(name, str) and os.path.basename(name).startswith(".tmp-")):
        exc.filename = str(path)


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` whole."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{path.name}.", dir=path.parent))
    except OSError as exc:
        _name_path(exc, path.parent)
        raise
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_UMASK)        # mkdtemp makes 0700; give the usual folder mode
        if path.exists():
            old = path.with_name(f".tmp-old-{path.name}.{os.getpid()}")
            os.replace(path, old)
            try:
                os.replace(tmp, path)
            except OSError:
                os.replace(old, path)         # the previous folder back in its place
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        _name_path(exc, path, tmp)
        raise


COMMIT_PREFIX = ".tmp-commit."
_COMMITTING = "COMMITTING"     # in a staging folder: its outputs are complete; move them in


@contextlib.contextmanager
def atomic_group(folder: str | Path, names: Sequence[str]) -> Iterator[Path]:
    """Yield a staging folder; on success the entries ``names`` written into it (files or
    folders, every one of them) replace ``folder/<name>`` together, all of them or none.

    The commit writes a marker into the staging folder (the commit point), then moves each old
    entry aside and each new one in. A failure of one of these renames (EBUSY, EXDEV, ...) puts
    everything back and raises; a process killed during them leaves the marker, and
    ``clean_temporaries`` (run by the next writer holding the folder's lock) completes the
    commit. Before the commit point an interruption leaves only the staging folder (cleaned).
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=COMMIT_PREFIX, dir=folder))
    except OSError as exc:
        _name_path(exc, folder)
        raise
    new = staging / "new"
    try:
        new.mkdir()
        yield new
        missing = [n for n in names if not os.path.lexists(new / n)]
        if missing:
            raise FileNotFoundError(errno.ENOENT, "not written into the staging folder", str(new / missing[0]))
        for n in names:
            os.chmod(new / n, DIR_MODE if (new / n).is_dir() else FILE_MODE)
        (staging / "old").mkdir()
        marker = staging / _COMMITTING
        marker.write_text("\n".join(names) + "\n")
        with open(marker, "rb") as fh:
            os.fsync(fh.fileno())
        _fsync_dir(staging)
        done: list[tuple[Path, Path]] = []    # renames made, in order
        try:
            for n in names:
                if os.path.lexists(folder / n):
                    os.replace(folder / n, staging / "old" / n)
                    done.append((folder / n, staging / "old" / n))
                os.replace(new / n, folder / n)
                done.append((new / n, folder / n))
        except OSError:
            try:
                for src, dst in reversed(done):
                    os.replace(dst, src)
            except OSError:
                pass          # the marker stays: the next clean_temporaries completes the commit
            else:
                marker.unlink()
            raise
        marker.unlink()
        _fsync_dir(folder)
    except BaseException as exc:
        if not (staging / _COMMITTING).exists():
            shutil.rmtree(staging, ignore_errors=True)
        _name_path(exc, folder, new)
        raise
    shutil.rmtree(staging, ignore_errors=True)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):     # not every file system lets a folder be opened
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def complete_commit(staging: Path) -> None:
    """Finish the commit an ``atomic_group`` staging folder holds (its marker written), then remove it."""
    folder = staging.parent
    marker = staging / _COMMITTING
    if marker.is_file():
        for n in [n for n in marker.read_text().split("\n") if n]:
            new, old, dest = staging / "new" / n, staging / "old" / n, folder / n
            if not os.path.lexists(new):
                continue                       # already moved in
            if os.path.lexists(dest) and not os.path.lexists(old):
                (old.parent).mkdir(exist_ok=True)
                os.replace(dest, old)
            os.replace(new, dest)
    shutil.rmtree(staging, ignore_errors=True)


def clean_temporaries(folder: str | Path, *, recursive: bool = True) -> int:
    """Remove leftovers of interrupted atomic writes under ``folder`` (only directly in it
    with ``recursive=False``), completing an ``atomic_group`` commit that was interrupted
    after its commit point; returns how many. Call it holding the folder's lock."""
    n = 0
    base = Path(folder)
    for p in sorted(base.glob(f"{COMMIT_PREFIX}*")):
        complete_commit(p)
        n += 1
    for p in sorted(base.rglob(".tmp-*") if recursive else base.glob(".tmp-*")):
        if not os.path.lexists(p):
            continue                           # inside a folder removed just before
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        n += 1
    return n


RUN_LOCK = "ingest.lock"   # a run's lock-file name where its folder cannot be locked (dir_lock)


@contextlib.contextmanager
def dir_lock(folder: str | Path, fallback: str, *, busy: Callable[[], BaseException]) -> Iterator[None]:
    """Hold an exclusive flock on ``folder`` itself (no file is made: a failed stage leaves the
    folder as it was); where a file system cannot lock a folder (NFS), on the file
    ``<folder>/.fusionctl/<fallback>`` instead (``folder_lock``)."""
    import fcntl

    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise busy() from None
        except OSError:
            with folder_lock(folder, fallback, busy=busy):
                yield
            return
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def folder_lock(folder: str | Path, name: str = "lock", *, busy: Callable[[], BaseException]) -> Iterator[None]:
    """Hold ``<folder>/.fusionctl/<name>`` exclusively (raises ``busy()`` when another process
    holds it); the kernel releases it when the process ends, killed or not."""
    import fcntl

    d = Path(folder) / ".fusionctl"
    d.mkdir(parents=True, exist_ok=True)
    fh = open(d / name, "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise busy() from None
        yield
    finally:
        fh.close()
