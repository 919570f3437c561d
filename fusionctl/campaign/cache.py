"""Stage manifests: what makes a stage's outputs up to date.

Every finished stage leaves ``<dir>/.fusionctl/<stage>.json``, written atomically
AFTER its outputs, holding

    key       SHA-256 of {stage, fusionctl version and source digest, config hash, input hashes}
    inputs    the input hashes (upstream stages' keys, or raw files' SHA-256)
    outputs   {relative path: [size, mtime_ns]} of every file the stage wrote

A stage is up to date when its manifest exists, its key equals the key computed
now, and every output still has the recorded size and mtime. An interrupted stage
has no (matching) manifest and runs again. Keys chain: a stage's inputs are the keys
of the stages it reads from, so checking a campaign hashes no big file again; raw
files are hashed once and then recognised by (size, mtime_ns) in ``digests.json``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from fusionctl.io.atomic import write_text
from fusionctl.io.digest import file_sha256

STATE_DIR = ".fusionctl"
DIGESTS = "digests.json"


def state_dir(base: str | Path) -> Path:
    return Path(base) / STATE_DIR


def manifest_path(base: str | Path, stage: str) -> Path:
    """``<base>/.fusionctl/<stage>.json`` (``stage`` is a file-safe id such as ``estimate-ekf``)."""
    return state_dir(base) / f"{stage}.json"


_CODE_SUFFIXES = (".py", ".toml", ".j2", ".css", ".js", ".json")
_NOT_STAGE_CODE = ("cli", "bench", "pipelines", "__pycache__")


def source_digest(package_dir: str | Path) -> str:
    """SHA-256 over the files of a package that stages run (code, models, schemas, templates).

    Walks ``package_dir`` following symbolic links (schemas/ and reports/ are linked in),
    leaving out the command line, the benchmarks and the shipped pipelines, which produce no
    stage output of their own.
    """
    base = Path(package_dir)
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(base, followlinks=True):
        dirnames[:] = sorted(d for d in dirnames if d not in _NOT_STAGE_CODE)
        for name in sorted(filenames):
            if name.endswith(_CODE_SUFFIXES):
                path = Path(dirpath) / name
                h.update(path.relative_to(base).as_posix().encode() + b"\0")
                h.update(bytes.fromhex(file_sha256(path)))
    return h.hexdigest()


@functools.cache
def code_version() -> str:
    """fusionctl's version plus a digest of its source: an edited checkout recomputes, as an upgrade does."""
    import fusionctl

    return f"{fusionctl.__version__}+{source_digest(Path(fusionctl.__file__).parent)[:16]}"


def stage_key(stage: str, version: str, config_hash: str, inputs: Mapping[str, str]) -> str:
    """The key a stage's manifest must hold for its outputs to be up to date."""
    blob = json.dumps({"stage": stage, "version": version, "config": config_hash,
                       "inputs": dict(sorted(inputs.items()))}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def read_manifest(path: str | Path) -> dict[str, Any] | None:
    """The manifest at ``path``, or None when it is missing or unreadable (then the stage reruns)."""
    try:
        with open(path, "rb") as fh:
            doc = json.loads(fh.read())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("key"), str) else None


def output_files(base: Path, outputs: Iterable[str | Path]) -> list[Path]:
    """Every file under the declared outputs (files or folders), temporaries of atomic writes excluded."""
    files: list[Path] = []
    for out in outputs:
        p = Path(out)
        p = p if p.is_absolute() else base / p
        if p.is_file():
            files.append(p)
        elif p.is_dir():
            for root, dirs, names in os.walk(p):
                dirs[:] = sorted(d for d in dirs if not d.startswith(".tmp-"))
                files.extend(Path(root) / n for n in sorted(names) if not n.startswith(".tmp-"))
    return files


def _rel(base: Path, p: Path) -> str:
    try:
        return p.relative_to(base).as_posix()
    except ValueError:
        return str(p)


def stat_outputs(base: Path, files: Iterable[Path]) -> dict[str, list[int]]:
    out = {}
    for f in files:
        st = f.stat()
        out[_rel(base, f)] = [st.st_size, st.st_mtime_ns]
    return out


def write_manifest(path: str | Path, *, stage: str, key: str, version: str, config_hash: str,
                   inputs: Mapping[str, str], base: Path, outputs: Iterable[str | Path],
                   result: Any = None) -> dict[str, Any]:
    """Record a finished stage (call only after all its outputs are in place)."""
    doc = {"stage": stage, "key": key, "version": version, "config_hash": config_hash,
           "inputs": dict(sorted(inputs.items())),
           "outputs": stat_outputs(base, output_files(base, outputs)), "result": result}
    write_text(path, json.dumps(doc, indent=1, sort_keys=True, default=str))
    return doc


def is_up_to_date(manifest: Mapping[str, Any] | None, key: str, base: Path) -> bool:
    """True when ``manifest`` holds ``key`` and every recorded output is unchanged on disk."""
    if manifest is None or manifest.get("key") != key:
        return False
    outputs = manifest.get("outputs")
    if not isinstance(outputs, dict) or not outputs:
        return False
    for rel, (size, mtime_ns) in outputs.items():
        p = Path(rel)
        p = p if p.is_absolute() else base / p
        try:
            st = p.stat()
        except OSError:
            return False
        if st.st_size != size or st.st_mtime_ns != mtime_ns:
            return False
    return True


def remove_manifest(path: str | Path) -> None:
    Path(path).unlink(missing_ok=True)


class DigestCache:
    """SHA-256 of files under one folder, remembered by (size, mtime_ns) in ``.fusionctl/digests.json``."""

    def __init__(self, base: str | Path) -> None:
        self.base = Path(base)
        self.path = state_dir(self.base) / DIGESTS
        self._dirty = False
        try:
            self._entries: dict[str, list] = json.loads(self.path.read_text())
            if not isinstance(self._entries, dict):
                self._entries = {}
        except (OSError, ValueError):
            self._entries = {}

    def digest(self, path: Path) -> str:
        st = path.stat()
        rel = _rel(self.base, path)
        hit = self._entries.get(rel)
        if isinstance(hit, list) and len(hit) == 3 and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        sha = file_sha256(path)
        self._entries[rel] = [st.st_size, st.st_mtime_ns, sha]
        self._dirty = True
        return sha

    def files_digest(self, files: Iterable[Path]) -> str:
        """One hash over the relative names and contents of ``files``."""
        h = hashlib.sha256()
        for f in sorted(files):
            h.update(_rel(self.base, f).encode() + b"\0" + self.digest(f).encode() + b"\n")
        return h.hexdigest()

    def save(self) -> None:
        if self._dirty:
            write_text(self.path, json.dumps(self._entries, indent=0, sort_keys=True))
            self._dirty = False
