"""Shared pieces of the fuzz tests: hypothesis settings, file mutations, the "only our error" check.

Mutations are what happens to real files: cut off, a byte flipped, bytes inserted or
deleted, a line duplicated, dropped or swapped, the delimiter or the line ends changed,
a cell made NaN, empty or 1000 times larger. A fuzzed call must return normally or raise
a FusionError subclass: any other exception is a crash, any call that runs past
``HANG_S`` seconds a hang.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import faulthandler
import os
import re
import signal
from collections.abc import Callable, Iterator
from typing import Any

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from fusionctl.errors import FusionError

HANG_S = 60           # one call of a reader or parser on a file of a few kB: far above any honest run
IN_CI = bool(os.environ.get("CI"))
SCALE = max(1, int(os.environ.get("FUZZ_SCALE", "1") or 1))   # FUZZ_SCALE=20: fuzz harder, locally


def fuzz_settings(max_examples: int) -> settings:
    """Bounded, no deadline flakiness on a loaded 2-core machine, reproducible in CI.

    In CI (``CI`` set) the examples are derandomized: the same inputs every run, so a red CI
    is a real regression and not a new random find; locally each run explores new inputs and
    hypothesis keeps failures in .hypothesis/ to replay them first.
    """
    return settings(max_examples=max_examples * SCALE, deadline=None, derandomize=IN_CI, database=None if IN_CI else
                    settings.default.database, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


class Hang(Exception):
    """A fuzzed call ran longer than HANG_S (raised from SIGALRM, so it names where it was)."""


@contextlib.contextmanager
def no_hang(seconds: float = HANG_S) -> Iterator[None]:
    """Fail a call that runs past ``seconds``; a call stuck in native code ends the process
    with a traceback (faulthandler) instead of hanging CI."""
    def alarm(signum, frame):
        raise Hang(f"still running after {seconds:g} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    faulthandler.dump_traceback_later(3 * seconds, exit=True)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        faulthandler.cancel_dump_traceback_later()


def only_fusion_errors(fn: Callable[[], Any]) -> Any:
    """Call ``fn``: its result, or None when it raised a FusionError. Anything else propagates."""
    with no_hang():
        try:
            return fn()
        except FusionError as exc:
            # the message must be printable and say something
            assert str(exc).strip(), "a FusionError with an empty message"
            return None


# --------------------------------------------------------------------------- byte mutations

def _lines(data: bytes) -> list[bytes]:
    return data.splitlines(keepends=True)


@st.composite
def mutation(draw, data: bytes) -> bytes:
    """One realistic damage of ``data``."""
    kind = draw(st.sampled_from([
        "truncate", "flip", "insert", "delete", "dup_line", "drop_line", "swap_lines",
        "delimiter", "line_ends", "cell", "garbage_line", "empty", "scale",
    ]))
    n = len(data)
    if kind == "empty" or n == 0:
        return b""
    if kind == "truncate":
        return data[:draw(st.integers(0, n - 1))]
    if kind == "flip":
        i = draw(st.integers(0, n - 1))
        return data[:i] + bytes([data[i] ^ draw(st.integers(1, 255))]) + data[i + 1:]
    if kind == "insert":
        i = draw(st.integers(0, n))
        return data[:i] + draw(st.binary(min_size=1, max_size=16)) + data[i:]
    if kind == "delete":
        i = draw(st.integers(0, n - 1))
        return data[:i] + data[i + draw(st.integers(1, 64)):]
    lines = _lines(data)
    if kind in ("dup_line", "drop_line", "swap_lines", "garbage_line") and lines:
        i = draw(st.integers(0, len(lines) - 1))
        if kind == "dup_line":
            lines.insert(i, lines[i])
        elif kind == "drop_line":
            del lines[i]
        elif kind == "swap_lines":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            lines.insert(i, draw(st.sampled_from([b"\n", b"\r\n", b"nan nan nan\n", b"# comment\n", b";;;\n",
                                                  b"\x00\x00\n", b"1e309,1e309\n", "µ\u2028\n".encode()])))
        return b"".join(lines)
    if kind == "delimiter":
        a, b = draw(st.sampled_from([(b" ", b","), (b"\t", b";"), (b";", b","), (b",", b"\t"), (b",", b";"),
                                     (b".", b","), (b" ", b"\t")]))
        return data.replace(a, b)
    if kind == "line_ends":
        a, b = draw(st.sampled_from([(b"\r\r\n", b"\n"), (b"\n", b"\r\n"), (b"\r\n", b"\n"), (b"\n", b"\r")]))
        return data.replace(a, b)
    if kind in ("cell", "scale"):
        numbers = list(re.finditer(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?", data))
        if not numbers:
            return data
        m = numbers[draw(st.integers(0, len(numbers) - 1))]
        if kind == "cell":
            new = draw(st.sampled_from([b"NaN", b"nan", b"", b"inf", b"-inf", b"1e400", b"0x1F", b"1,5", b"--1",
                                        b"9" * 30, b"null", b"N/A"]))
        else:
            try:
                v = float(m.group()) * draw(st.sampled_from([1e3, 1e-3, -1.0, 0.0, 1e9]))
            except ValueError:
                return data
            new = repr(v).encode()
        return data[:m.start()] + new + data[m.end():]
    return data


@st.composite
def damaged(draw, seeds: dict[str, bytes]) -> tuple[str, bytes]:
    """(seed name, bytes) of one seed file with one to three mutations."""
    name = draw(st.sampled_from(sorted(seeds)))
    data = seeds[name]
    for _ in range(draw(st.integers(1, 3))):
        data = draw(mutation(data))
    return name, data


# --------------------------------------------------------------------------- TOML values

toml_scalars = st.one_of(
    st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=20), st.sampled_from(["", "ur5e", "none", "fit", "../../etc/passwd", "/etc/passwd",
                                           "<script>alert(1)</script>", "triangle", "calibration", "rtde"]),
    st.dates(), st.times(), st.datetimes(min_value=dt.datetime(1, 1, 2), max_value=dt.datetime(9999, 12, 30)),
)
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=7), st.dictionaries(st.text(min_size=1, max_size=12), inner, max_size=4)),
    max_leaves=12)


def paths_of(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a TOML document (into tables and arrays of tables)."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append(prefix + (k,))
            out += paths_of(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            if isinstance(v, dict):
                out.append(prefix + (i,))
                out += paths_of(v, prefix + (i,))
    return out


@st.composite
def edited_doc(draw, doc: dict) -> dict:
    """``doc`` (a parsed TOML document) with one to three keys set to random values, removed or added."""
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        paths = paths_of(doc)
        action = draw(st.sampled_from(["set", "set", "delete", "add"]))
        if not paths or action == "add":
            target = doc
            if paths and draw(st.booleans()):
                p = draw(st.sampled_from(paths))
                parent = _get(doc, p)
                if isinstance(parent, dict):
                    target = parent
            target[draw(st.sampled_from(["name", "robot", "file", "format", "options", "extra", "seed", "x",
                                         "path", "label", "config", "calibration"]))] = draw(toml_values)
            continue
        p = draw(st.sampled_from(paths))
        parent = _get(doc, p[:-1])
        if action == "delete":
            del parent[p[-1]]
        else:
            parent[p[-1]] = draw(toml_values)
    return doc


def _get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def toml_text(doc: dict) -> str | None:
    """The TOML text of ``doc``, or None when TOML cannot express it (tomli_w refuses)."""
    import tomli_w

    try:
        return tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return None
