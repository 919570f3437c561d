"""fusionctl.io.digest: the SHA-256 of files, mapped in windows, equals hashlib's of the bytes."""

from __future__ import annotations

import hashlib
import os

import pytest

from fusionctl.io import digest


@pytest.mark.parametrize("size", [0, 1, 4095, 3 * 4096 + 7])
def test_file_sha256_across_window_edges(tmp_path, monkeypatch, size):
    monkeypatch.setattr(digest, "WINDOW_BYTES", 4096)        # several windows, a partial last one
    data = os.urandom(size)
    f = tmp_path / "f.bin"
    f.write_bytes(data)
    assert digest.file_sha256(f) == hashlib.sha256(data).hexdigest()


def test_update_with_file_continues_a_running_hash(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.write_bytes(b"first file\n")
    b.write_bytes(os.urandom(20000))
    h = hashlib.sha256(b"prefix")
    digest.update_with_file(h, a)
    digest.update_with_file(h, b)
    assert h.hexdigest() == hashlib.sha256(b"prefix" + a.read_bytes() + b.read_bytes()).hexdigest()


def test_a_fifo_is_read_not_mapped(tmp_path):
    import threading

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    data = os.urandom(70000)
    writer = threading.Thread(target=lambda: fifo.write_bytes(data))
    writer.start()
    try:
        assert digest.file_sha256(fifo) == hashlib.sha256(data).hexdigest()
    finally:
        writer.join(5)
