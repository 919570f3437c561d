"""Run folders outside the campaign root are copied in, never written to.

A pipeline's ``[runs]`` may name recordings anywhere (folders and globs are relative to
the pipeline file). The campaign writes streams/, aligned/, estimates/, evaluation/,
report/ and .fusionctl/ into every run it processes, so a run folder outside ``--root``
is mirrored into ``<root>/<run name>`` first and processed there: its inputs only
(run.toml, raw/, truth.parquet, and any other file run.toml's ``[devices]`` or
``calibration`` names inside the folder). The source folder is only read.

The mirror is brought up to date at every invocation, file by file (size and mtime, or
the target of a symbolic link, which is copied as a link so that run.toml's rule that raw
files lie inside the run folder holds for the copy as it did for the source). Which
folder a copy mirrors and which files it copied are kept in
``<copy>/.fusionctl/source.json``; only those files are ever replaced or removed.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import fusionctl.campaign.cache as cache
from fusionctl.errors import ConfigError, FusionError
from fusionctl.io.atomic import atomic_path, write_text

RECORD = "source.json"
_INPUT_FILES = ("run.toml", "truth.parquet")   # truth.parquet: folders from before truth/
_INPUT_DIRS = ("raw", "truth")


@dataclass(frozen=True)
class Source:
    """Where a copied run comes from, and how the pipeline named it (for error messages)."""

    dir: Path          # the run folder outside the root (resolved)
    key: str           # e.g. "runs.folders[0]" or "runs.glob"
    spelled: str       # the folder as the pipeline wrote it (or the glob match)
    line: int | None = None   # of the key in the pipeline file


def record_path(copy: Path) -> Path:
    return cache.state_dir(copy) / RECORD


def read_record(copy: Path) -> dict[str, Any] | None:
    """``<copy>/.fusionctl/source.json`` ({"source", "files"}), None when absent or unreadable."""
    try:
        doc = json.loads(record_path(copy).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("source"), str):
        return None
    files = doc.get("files")
    doc["files"] = [f for f in files if isinstance(f, str)] if isinstance(files, list) else []
    return doc


def check_copy(src: Source, copy: Path, info: Any, *, file: Path) -> None:
    """Refuse (ConfigError naming the pipeline ``file`` and ``src.key``) what a copy cannot do:
    keep a calibration run.toml names by a relative path outside the run folder, or take a
    folder of the root that is not the campaign's copy of some run."""
    where = {"file": file, "key": src.key, "line": src.line}
    if info is not None and info.calibration is not None:
        raw = info.raw.get("calibration")
        if isinstance(raw, str) and not Path(raw).is_absolute() and \
                not info.calibration.is_relative_to(src.dir):
            raise ConfigError(f"'{src.spelled}' lies outside --root, so the campaign processes a copy of it, "
                              f"but its run.toml names the calibration '{raw}' outside the run folder, which "
                              "the copy cannot keep: give it as an absolute path or move it into the run folder",
                              **where)
    if (copy.exists() or copy.is_symlink()) and read_record(copy) is None:
        raise ConfigError(f"'{src.spelled}' lies outside --root, so the campaign would copy it to {copy}, "
                          "which exists and is not such a copy; move that folder or choose another --root",
                          **where)


def input_files(src: Path, info: Any) -> list[str]:
    """The inputs of run folder ``src``, relative POSIX paths: run.toml, truth.parquet, every
    file under raw/, and the device and calibration files run.toml names inside ``src``."""
    out: set[str] = set()
    for name in _INPUT_FILES:
        if (src / name).is_file() or (src / name).is_symlink():
            out.add(name)
    roots = [src / d for d in _INPUT_DIRS]
    if info is not None:
        named = [dev.file for dev in info.devices.values()]
        if info.calibration is not None:
            named.append(info.calibration)
        for p in named:
            # outside the folder: read_run_toml refuses such a device file; a calibration there is absolute
            if not p.is_relative_to(src) or not (p.exists() or p.is_symlink()):
                continue
            if p.is_dir() and not p.is_symlink():
                roots.append(p)                                 # a ROS 2 bag folder
            else:
                out.add(p.relative_to(src).as_posix())
    for r in roots:
        if r.is_symlink() or not r.is_dir():
            if r.is_symlink():
                out.add(r.relative_to(src).as_posix())
            continue
        for base, dirs, names in os.walk(r):
            b = Path(base)
            for d in list(dirs):
                if (b / d).is_symlink():      # a linked folder is copied as the link
                    out.add((b / d).relative_to(src).as_posix())
                    dirs.remove(d)
            dirs[:] = sorted(d for d in dirs if not d.startswith(".tmp-"))
            out.update((b / n).relative_to(src).as_posix() for n in names if not n.startswith(".tmp-"))
    return sorted(out)


def _same(a: Path, b: Path) -> bool:
    if a.is_symlink() or b.is_symlink():
        return a.is_symlink() and b.is_symlink() and os.readlink(a) == os.readlink(b)
    try:
        sa, sb = a.stat(), b.stat()
    except OSError:
        return False
    return sa.st_size == sb.st_size and sa.st_mtime_ns == sb.st_mtime_ns


def _copy_one(a: Path, b: Path) -> None:
    if b.is_dir() and not b.is_symlink():
        shutil.rmtree(b)
    if not a.is_symlink():
        with atomic_path(b) as tmp:
            shutil.copy2(a, tmp)          # keeps the mtime, which the next check compares
        return
    # A link is made beside its final name and renamed (atomic_path would open and chmod
    # the link's target, which may lie outside the root).
    b.parent.mkdir(parents=True, exist_ok=True)
    tmp = b.with_name(f".tmp-{b.name}.{os.getpid()}")
    tmp.unlink(missing_ok=True)
    os.symlink(os.readlink(a), tmp)
    os.replace(tmp, b)


def sync_copy(src: Path, copy: Path, info: Any) -> list[str]:
    """Bring the copy of run folder ``src`` at ``copy`` up to date; returns the files copied.

    Writes nothing when the copy is up to date. Else the record is written first (naming
    every file the copy may hold), so a copy interrupted at any point is recognised as the
    campaign's and completed next time.
    """
    wanted = input_files(src, info)
    old = read_record(copy)
    previous = old["files"] if old is not None else []
    todo = [rel for rel in wanted if not _same(src / rel, copy / rel)]
    stale = sorted(set(previous) - set(wanted))          # inputs the source no longer has
    final = {"source": str(src), "files": wanted}
    if not todo and not stale and old == final:
        return []
    write_text(record_path(copy), json.dumps({"source": str(src), "files": sorted(set(previous) | set(wanted))},
                                             indent=1) + "\n")
    for rel in todo:
        try:
            _copy_one(src / rel, copy / rel)
        except OSError as exc:
            raise FusionError(f"cannot copy this run input into the campaign root: {exc.strerror or exc}",
                              file=src / rel) from None
    for rel in stale:
        p = copy / rel
        if p.is_symlink() or p.is_file():
            p.unlink()
    write_text(record_path(copy), json.dumps(final, indent=1) + "\n")
    return todo


def copy_message(name: str, src: Path | str, copy: Path | str, n: int) -> str:
    """One line saying that (and where) input files of a run outside the root were copied in."""
    return (f"run '{name}' lies outside --root: {n} input file(s) copied from {src} to {copy}, "
            "where it is processed; the source folder is only read")
