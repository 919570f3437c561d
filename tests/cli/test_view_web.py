"""`fusionctl view --web`: rerun's web viewer served headless on a loopback port, answering, then stopped."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from tests.support.processes import CLI, child_env
from click.testing import CliRunner

from fusionctl.cli import cli


@pytest.fixture
def recording(tmp_path):
    import rerun as rr

    rec = rr.RecordingStream("fusionctl-test")
    path = tmp_path / "recording.rrd"
    rec.save(path)
    rec.log("world/points", rr.Points3D(np.zeros((3, 3))))
    rec.flush()
    rec.disconnect()
    assert path.stat().st_size > 0
    return path


@pytest.mark.slow
def test_web_viewer_answers_on_a_free_loopback_port_and_stops(recording, tmp_path):
    from fusionctl.report.viewer import free_port

    port = free_port()
    env = child_env()
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    proc = subprocess.Popen([*CLI, "view", str(recording), "--web", "--port", str(port), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        doc = json.loads(proc.stdout.readline())
        assert doc["recording"] == str(recording) and doc["url"].startswith(f"http://127.0.0.1:{port}/?url=")
        page = None
        for _ in range(100):                       # the server thread may need a moment
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as res:
                    page = (res.status, res.read().decode("utf-8", "replace"))
                break
            except OSError:
                time.sleep(0.1)
        assert page is not None and page[0] == 200 and "rerun" in page[1].lower()
        grpc_port = int(doc["grpc"].rsplit(":", 1)[1].split("/")[0])
        with socket.create_connection(("127.0.0.1", grpc_port), timeout=2):
            pass                                   # the recording's gRPC server listens too
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2)


def test_without_a_display_the_message_offers_web(recording, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    res = CliRunner().invoke(cli, ["view", str(recording)])
    assert res.exit_code == 1 and "no display available" in res.stderr
    assert f"fusionctl view {recording} --web" in res.stderr
    res = CliRunner().invoke(cli, ["view", str(recording), "--json", "--print-command"])
    doc = json.loads(res.stdout)
    assert doc["recording"] == str(recording) and doc["command"][-1] == str(recording) and doc["url"] is None
