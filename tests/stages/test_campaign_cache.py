"""Manifests, digests and the graph runner in isolation (no worker processes)."""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import os
from pathlib import Path

import pytest

from fusionctl.campaign import cache
from fusionctl.campaign.graph import GraphError, Node, run_graph
from fusionctl.campaign.tasks import execute
from fusionctl.errors import DataError


class InProcess:
    """An executor running each task when submitted (the graph logic without processes)."""

    name = "inline"
    capacity = 1

    def submit(self, task):
        fut = cf.Future()
        fut.set_result(execute(task))
        return fut

    def wait(self, futures, timeout=None):
        return set(futures)

    def result(self, fut, task):
        return fut.result()

    def close(self):
        pass


def write_file(*, path: str, text: str) -> dict:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)
    return {}


def fail(*, message: str) -> dict:
    raise DataError(message, file="input.csv", line=3)


def test_stage_key_depends_on_every_part():
    base = cache.stage_key("ingest", "0.1.0", "c", {"raw": "a"})
    assert base == cache.stage_key("ingest", "0.1.0", "c", {"raw": "a"})
    others = {cache.stage_key("ingest", "0.2.0", "c", {"raw": "a"}),
              cache.stage_key("ingest", "0.1.0", "d", {"raw": "a"}),
              cache.stage_key("ingest", "0.1.0", "c", {"raw": "b"}),
              cache.stage_key("report", "0.1.0", "c", {"raw": "a"})}
    assert base not in others and len(others) == 4


def test_manifest_up_to_date_only_with_same_key_and_unchanged_outputs(tmp_path):
    out = tmp_path / "estimates" / "rpd.parquet"
    out.parent.mkdir()
    out.write_bytes(b"1234")
    m = cache.manifest_path(tmp_path, "estimate-rpd")
    cache.write_manifest(m, stage="estimate-rpd", key="k1", version="v", config_hash="c", inputs={},
                         base=tmp_path, outputs=["estimates"])
    doc = cache.read_manifest(m)
    assert doc["outputs"] == {"estimates/rpd.parquet": [4, out.stat().st_mtime_ns]}
    assert cache.is_up_to_date(doc, "k1", tmp_path)
    assert not cache.is_up_to_date(doc, "k2", tmp_path)
    os.utime(out, ns=(out.stat().st_atime_ns, out.stat().st_mtime_ns + 1000))
    assert not cache.is_up_to_date(doc, "k1", tmp_path)
    out.unlink()
    assert not cache.is_up_to_date(doc, "k1", tmp_path)
    m.write_text('{"key": "k1", "outputs": ')          # a torn manifest counts as none
    assert cache.read_manifest(m) is None


def test_digest_cache_hashes_once_and_notices_changes(tmp_path):
    f = tmp_path / "raw" / "rtde.csv"
    f.parent.mkdir()
    f.write_bytes(b"timestamp actual_q_0\r\r\n1.0 0.5\r\r\n")
    dc = cache.DigestCache(tmp_path)
    assert dc.digest(f) == hashlib.sha256(f.read_bytes()).hexdigest()
    dc.save()
    again = cache.DigestCache(tmp_path)
    again._entries["raw/rtde.csv"][2] = "remembered"        # proves the stored digest is reused
    assert again.digest(f) == "remembered"
    f.write_bytes(b"timestamp actual_q_0\r\r\n1.0 0.6\r\r\n")
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10_000))
    assert again.digest(f) == hashlib.sha256(f.read_bytes()).hexdigest()


def test_graph_skips_blocks_and_names_the_root_cause(tmp_path):
    a = Node(id="r/a", stage="a", base=tmp_path, run="r", func=write_file, config={"v": 1},
             kwargs={"path": str(tmp_path / "a.txt"), "text": "A"}, outputs=("a.txt",))
    b = Node(id="r/b", stage="b", base=tmp_path, run="r", func=fail, config={}, deps=("r/a",),
             kwargs={"message": "column 'x' is not numeric"}, outputs=("b.txt",))
    c = Node(id="r/c", stage="c", base=tmp_path, run="r", func=write_file, config={}, deps=("r/b",),
             kwargs={"path": str(tmp_path / "c.txt"), "text": "C"}, outputs=("c.txt",))
    d = Node(id="r/d", stage="d", base=tmp_path, run="r", func=write_file, config={}, deps=("r/c",),
             kwargs={"path": str(tmp_path / "d.txt"), "text": "D"}, outputs=("d.txt",))
    states = run_graph([a, b, c, d], InProcess(), version="v")
    assert [states[n].status for n in ("r/a", "r/b", "r/c", "r/d")] == ["computed", "failed", "blocked", "blocked"]
    assert states["r/b"].error == "input.csv, line 3: column 'x' is not numeric"
    assert states["r/c"].error == states["r/d"].error == "not run: r/b failed"
    again = run_graph([a], InProcess(), version="v")
    assert again["r/a"].status == "skipped" and again["r/a"].key == states["r/a"].key
    changed = Node(**{**a.__dict__, "config": {"v": 2}})
    assert run_graph([changed], InProcess(), version="v")["r/a"].status == "computed"


def test_stage_that_writes_less_than_it_declares_fails(tmp_path):
    n = Node(id="r/x", stage="x", base=tmp_path, run="r", func=write_file, config={},
             kwargs={"path": str(tmp_path / "other.txt"), "text": "?"}, outputs=("x.txt",))
    st = run_graph([n], InProcess(), version="v")["r/x"]
    assert st.status == "failed" and "did not write x.txt" in st.error
    assert not cache.manifest_path(tmp_path, "x").exists()


def test_graph_refuses_unknown_dependencies_and_cycles(tmp_path):
    a = Node(id="a", stage="a", base=tmp_path, func=write_file, config={}, deps=("b",))
    with pytest.raises(GraphError, match="unknown node b"):
        run_graph([a], InProcess(), version="v")
    b = Node(id="b", stage="b", base=tmp_path, func=write_file, config={}, deps=("a",))
    with pytest.raises(GraphError, match="cycle"):
        run_graph([a, b], InProcess(), version="v")


def test_graph_order_is_the_list_order_pass_by_pass(tmp_path):
    """Ready stages go in list order; one freed by a stage skipped in the same pass waits for
    the next pass when it comes earlier in the list (the order the determinism tests rely on)."""
    def node(nid, deps=()):
        return Node(id=nid, stage=nid, base=tmp_path, func=write_file, config={}, deps=deps,
                    kwargs={"path": str(tmp_path / f"{nid}.txt"), "text": nid}, outputs=(f"{nid}.txt",))

    nodes = [node("a1"), node("ev1", ("a1", "a2")), node("a2"), node("est2", ("a2",))]

    def order():
        seen: list[str] = []
        run_graph(nodes, InProcess(), version="v",
                  on_change=lambda n, st: seen.append(n.id) if st.status in ("computed", "skipped") else None)
        return seen

    assert order() == ["a1", "a2", "ev1", "est2"]       # computed: one at a time, each pass from the top
    assert order() == ["a1", "a2", "est2", "ev1"]       # skipped: est2 in a2's pass, ev1 in the next
