"""Atomic writes: nothing half-written under the final name, ordinary permissions when done."""

import os
import stat
from pathlib import Path

import pytest

from fusionctl.io.atomic import atomic_dir, atomic_path, clean_temporaries, write_text


def test_failed_write_leaves_neither_file_nor_temporary(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_finished_files_and_folders_get_umask_permissions_not_private_ones(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    write_text(tmp_path / "a.txt", "x")
    with atomic_dir(tmp_path / "folder") as d:
        (d / "b.txt").write_text("y")
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o666 & ~umask
    assert stat.S_IMODE((tmp_path / "folder").stat().st_mode) == 0o777 & ~umask


def test_atomic_dir_replaces_a_folder_whole_and_cleans_leftovers(tmp_path):
    target = tmp_path / "streams"
    target.mkdir()
    (target / "old.parquet").write_text("old")
    with atomic_dir(target) as d:
        (d / "new.parquet").write_text("new")
    assert sorted(p.name for p in target.iterdir()) == ["new.parquet"]
    (tmp_path / ".tmp-x.123").write_text("leftover")
    assert clean_temporaries(tmp_path) == 1 and not (tmp_path / ".tmp-x.123").exists()


# --- atomic_group: several outputs replaced together -------------------------------------------

def _group_folder(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    for name in ("a", "b"):
        (folder / name).mkdir()
        (folder / name / "x.txt").write_text(f"old {name}")
    (folder / "c.json").write_text("old c")
    return folder


def _state(folder):
    return {"a": (folder / "a" / "x.txt").read_text(), "b": (folder / "b" / "x.txt").read_text(),
            "c": (folder / "c.json").read_text(),
            "left": sorted(p.name for p in folder.iterdir() if p.name.startswith(".tmp-"))}


def _write_new(staging):
    for name in ("a", "b"):
        (staging / name).mkdir()
        (staging / name / "x.txt").write_text(f"new {name}")
    (staging / "c.json").write_text("new c")


def test_atomic_group_replaces_every_entry_together(tmp_path):
    from fusionctl.io.atomic import atomic_group

    folder = _group_folder(tmp_path)
    with atomic_group(folder, ("a", "b", "c.json")) as staging:
        _write_new(staging)
    assert _state(folder) == {"a": "new a", "b": "new b", "c": "new c", "left": []}


def test_a_failed_rename_in_the_commit_puts_every_entry_back(tmp_path, monkeypatch):
    """The mixed run of issue 14: a rename failing (EBUSY) between the three left new streams
    beside old aligned data. Now the renames made are undone: the old outputs, whole."""
    import errno

    from fusionctl.io.atomic import atomic_group

    folder = _group_folder(tmp_path)
    real, failed = os.replace, []

    def busy(src, dst):                  # the new b cannot be moved in, once
        if str(dst) == str(folder / "b") and not failed:
            failed.append(dst)
            raise OSError(errno.EBUSY, "Device or resource busy", str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", busy)
    with pytest.raises(OSError) as exc:
        with atomic_group(folder, ("a", "b", "c.json")) as staging:
            _write_new(staging)
    assert exc.value.errno == errno.EBUSY and exc.value.filename == str(folder / "b")
    assert _state(folder) == {"a": "old a", "b": "old b", "c": "old c", "left": []}


def test_a_commit_killed_after_its_commit_point_is_completed_by_the_next_cleaning(tmp_path, monkeypatch):
    """A process killed between the renames (here: every rename fails from the second on, so
    nothing can be put back either) leaves the marker; clean_temporaries completes the commit."""
    import errno

    from fusionctl.io.atomic import atomic_group

    folder = _group_folder(tmp_path)
    real, calls = os.replace, []

    def dies(src, dst):
        if str(Path(src).parent.parent).startswith(str(folder / ".tmp-commit.")) or \
                str(Path(dst).parent.parent).startswith(str(folder / ".tmp-commit.")):
            calls.append(dst)
            if len(calls) > 2:        # a's old moved aside and its new moved in, then nothing
                raise OSError(errno.EIO, "Input/output error", str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", dies)
    with pytest.raises(OSError):
        with atomic_group(folder, ("a", "b", "c.json")) as staging:
            _write_new(staging)
    monkeypatch.setattr(os, "replace", real)
    half = _state(folder)
    assert (half["a"], half["b"], half["c"]) == ("new a", "old b", "old c") and len(half["left"]) == 1
    assert clean_temporaries(folder, recursive=False) == 1
    assert _state(folder) == {"a": "new a", "b": "new b", "c": "new c", "left": []}


def test_an_interrupted_group_before_its_commit_point_is_removed_and_changes_nothing(tmp_path):
    from fusionctl.io.atomic import atomic_group

    folder = _group_folder(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        with atomic_group(folder, ("a", "b", "c.json")) as staging:
            _write_new(staging)
            raise KeyboardInterrupt
    assert _state(folder) == {"a": "old a", "b": "old b", "c": "old c", "left": []}


def test_an_oserror_names_the_output_not_the_temporary(tmp_path, monkeypatch):
    import errno

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as exc:
        write_text(tmp_path / "out" / "metrics.json", "{}")
    assert exc.value.filename == str(tmp_path / "out" / "metrics.json")
    assert list((tmp_path / "out").iterdir()) == []


def test_flushing_syncs_the_file_from_a_thread_during_the_body_and_raises_its_error(tmp_path, monkeypatch):
    import threading
    import time

    from fusionctl.io import atomic

    f = tmp_path / "f.bin"
    f.write_bytes(b"")
    synced, body_thread = [], threading.get_ident()
    real_fsync = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (synced.append((threading.get_ident(), os.fstat(fd).st_size)),
                                                        real_fsync(fd)))
    with atomic.flushing(f, interval_s=0.02):
        with open(f, "ab") as out:                 # the file grows while it is flushed
            for _ in range(5):
                out.write(b"x" * 4096)
                out.flush()
                time.sleep(0.03)
    assert len(synced) >= 3 and all(t != body_thread for t, _ in synced)
    assert synced[-1][1] == 5 * 4096               # the last flush saw the whole file

    def failing(fd):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(atomic.os, "fsync", failing)
    with pytest.raises(OSError, match="Input/output error"):
        with atomic.flushing(f, interval_s=0.01):
            time.sleep(0.03)
    with pytest.raises(ValueError, match="the body's"):      # the body's own error wins
        with atomic.flushing(f):
            raise ValueError("the body's")
