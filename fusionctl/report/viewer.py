"""Open a run's ``report/recording.rrd`` in the rerun viewer (a local desktop program), or serve
rerun's web viewer for it from this machine.

``viewer_command(target)`` finds the recording and the viewer and returns the command;
``open_viewer(target)`` runs it: the viewer reads the file. ``serve_web(target)`` serves the
recording and the web viewer over HTTP/gRPC on local ports (no display needed).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from urllib.parse import quote

from fusionctl.errors import FusionError


class ViewerError(FusionError):
    """The recording or the viewer is not there, or there is no display (exit 1)."""


def find_recording(target: str | Path) -> Path:
    """``target`` is a run directory (its report/recording.rrd) or an .rrd file."""
    p = Path(target)
    if p.is_file():
        if p.suffix != ".rrd":
            raise ViewerError("not a rerun recording (expected a run folder or an .rrd file)", file=p)
        return p
    if (p / "run.toml").is_file():
        rrd = p / "report" / "recording.rrd"
        if not rrd.is_file():
            raise ViewerError(f"no report/recording.rrd; run `fusionctl report {p}` first", file=p)
        return rrd
    if (p / "recording.rrd").is_file():  # the report folder itself
        return p / "recording.rrd"
    if (p / "campaign.json").is_file():
        raise ViewerError("a campaign has one recording per run; give one run folder", file=p)
    raise ViewerError("not a run folder (no run.toml) and not an .rrd file", file=p)


def viewer_executable() -> list[str]:
    """The rerun viewer shipped with rerun-sdk, else ``rerun`` on PATH."""
    try:
        import rerun_cli

        bundled = Path(rerun_cli.__file__).parent / "rerun"
        if bundled.is_file() and os.access(bundled, os.X_OK):
            return [str(bundled)]
    except ImportError:
        pass
    exe = shutil.which("rerun")
    if exe:
        return [exe]
    raise ViewerError("the rerun viewer is not installed (pip install rerun-sdk provides it)")


def viewer_command(target: str | Path) -> list[str]:
    """The command that opens ``target``'s recording in the viewer."""
    return viewer_executable() + [str(find_recording(target))]


def has_display() -> bool:
    """Whether a window can open here (always true off Linux/BSD; there, needs X11 or Wayland)."""
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def open_viewer(target: str | Path) -> int:
    """Run the viewer on ``target``'s recording and wait for it to close; returns its status."""
    cmd = viewer_command(target)
    if not has_display():
        raise ViewerError("no display available (DISPLAY and WAYLAND_DISPLAY are unset), so the viewer "
                          f"cannot open a window; run `fusionctl view {target} --web` to serve rerun's web "
                          f"viewer on this machine and open its URL in a browser, or copy {cmd[-1]} to a "
                          "machine with a display and run `rerun recording.rrd` there")
    status = subprocess.run(cmd, check=False).returncode
    if status != 0:
        raise ViewerError(f"the rerun viewer exited with status {status}", file=cmd[-1])
    return status


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on at ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def serve_web(target: str | Path, *, port: int | None = None, grpc_port: int | None = None,
              open_browser: bool = False) -> tuple[str, str]:
    """Serve ``target``'s recording with rerun's web viewer on this machine; returns (viewer URL, gRPC URI).

    rerun-sdk's ``serve_grpc`` holds the recording (loaded with ``log_file_from_path``) and
    ``serve_web_viewer`` serves the viewer's page on ``port`` (default: a free one); the URL
    opens the viewer connected to the recording. Both run in this process's background
    threads: keep the process alive while the page is in use. Needs no display.
    """
    rrd = find_recording(target)
    try:
        import rerun as rr
    except ImportError:
        raise ViewerError("rerun-sdk is not installed (pip install rerun-sdk)") from None
    port = free_port() if port is None else port
    try:
        rr.init("fusionctl-view", spawn=False)
        uri = rr.serve_grpc(grpc_port=free_port() if grpc_port is None else grpc_port)
        rr.log_file_from_path(rrd)
        rr.serve_web_viewer(web_port=port, open_browser=open_browser, connect_to=uri)
    except RuntimeError as exc:      # a port in use
        raise ViewerError(f"cannot serve the web viewer on port {port}: {exc}") from None
    return f"http://127.0.0.1:{port}/?url={quote(uri, safe='')}", uri
