"""The run's rerun recording (``recording.rrd``), returned as bytes for the stage to write.

Entity layout (positions in m in the robot base frame, z up; timeline ``time`` = s since
the first robot sample on the reference clock):

    /world/paths/<source>         every source's whole path (static line strip)
    /world/tcp/<source>           where each source puts the TCP now (moving point)
    /world/robot/chain            the kinematic chain base, link1..link6, flange, tool
    /world/robot/joints           the frame origins of that chain
    /errors/<ref>/<axis>          estimate - reference per axis (µm), one series per estimator;
                                  ref = tracker | truth (/errors/<ref>/<axis>/<name> per estimator
                                  when the estimators' samples differ)
    /signals/<stream>             the sensor streams as the report's streams figure shows them,
                                  one series per column (/signals/<stream>/<column> when a row
                                  is partly missing)
    /nis/<name>/<sensor>          normalised innovation squared per update

A blueprint opens on 3-D views (the paths alone; the arm with them) beside tabs of
error and signal plots.
"""

from __future__ import annotations

import numpy as np

from fusionctl.report import analysis
from fusionctl.report.model import RunData, colour

MAX_SERIES_POINTS = 20000
MOVING_HZ = 25.0


# The viewer's background is dark: the tracker, black on the report's white pages, is white here.
_ON_DARK = {"tracker": "#f2f2f2", "command": "#6b6b6b"}


def _rgb(hex_colour: str) -> list[int]:
    h = hex_colour.lstrip("#")
    return [int(h[i:i + 2], 16) for i in (0, 2, 4)]


def _part(name: str) -> str:
    import rerun as rr  # heavy: loaded when a recording is written

    return rr.escape_entity_path_part(str(name))


def _error_entities(ref: str, axis: str, series: dict) -> list[tuple[str, np.ndarray, list[str]]]:
    """[(entity path, times, estimator names)] of one axis's errors against ``ref``: one entity
    with a scalar per estimator when every estimator is at the same samples (the rule: errors
    are at the reference's samples), so the time column is stored once; else one per estimator."""
    first = next(iter(series.values())).t
    if all(len(es.t) == len(first) and np.array_equal(es.t, first) for es in series.values()):
        return [(f"errors/{ref}/{axis}", first, list(series))]
    return [(f"errors/{ref}/{axis}/{_part(name)}", es.t, [name]) for name, es in series.items()]


def run_recording(data: RunData) -> bytes:
    """Encode the run as an .rrd (with its default blueprint); empty bytes if nothing to show."""
    import matplotlib  # loaded by the report's figures anyway
    import rerun as rr  # heavy: loaded when a recording is written
    import rerun.blueprint as rrb

    rec = rr.RecordingStream("fusionctl", send_properties=True)
    stream = rec.binary_stream()
    rec.send_recording_name(f"fusionctl report: {data.name}")

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    extent = []
    for tr in [data.traces[k] for k in ("command", "truth", "tracker") if k in data.traces] + \
            data.estimate_traces():
        ok = np.all(np.isfinite(tr.xyz), axis=1)
        if not ok.any():
            continue
        sl = analysis.decimate(int(ok.sum()), MAX_SERIES_POINTS)
        pts = tr.xyz[ok][sl]
        t = tr.t[ok][sl]
        extent.append(np.vstack([pts.min(axis=0), pts.max(axis=0)]))
        # break the strip at tracker dropouts so no straight line bridges the gap
        dt = np.diff(t)
        cut = np.flatnonzero(dt > 3 * np.median(dt)) + 1 if len(dt) > 2 else np.array([], dtype=int)
        strips = [s for s in np.split(pts, cut) if len(s) > 1]
        # negative radii are UI points: the lines stay thin when zooming in on µm-scale offsets
        radius = -1.8 if tr.kind == "tracker" else -1.2
        rec.log(f"world/paths/{_part(tr.name)}",
                rr.LineStrips3D(strips, colors=[_rgb(_ON_DARK.get(tr.name, tr.colour))] * len(strips),
                                radii=[radius] * len(strips),
                                labels=[tr.label] * len(strips) if strips else None, show_labels=False),
                static=True)
        step = analysis.decimate(len(t), int(max(2, (t[-1] - t[0]) * MOVING_HZ)) if len(t) > 1 else 1)
        tm, pm = t[step], pts[step]
        rec.send_columns(f"world/tcp/{_part(tr.name)}", indexes=[rr.TimeColumn("time", duration=tm)],
                         columns=rr.Points3D.columns(positions=pm))
        rec.log(f"world/tcp/{_part(tr.name)}", rr.Points3D.from_fields(colors=[_rgb(_ON_DARK.get(tr.name, tr.colour))],
                                                                       radii=[-5.0]), static=True)

    if data.chain is not None:
        tc, frames = data.chain
        rec.send_columns("world/robot/chain", indexes=[rr.TimeColumn("time", duration=tc)],
                         columns=rr.LineStrips3D.columns(strips=list(frames)))
        rec.log("world/robot/chain", rr.LineStrips3D.from_fields(colors=[[90, 100, 120]], radii=[0.004]),
                static=True)
        rec.send_columns("world/robot/joints", indexes=[rr.TimeColumn("time", duration=np.repeat(tc, 1))],
                         columns=rr.Points3D.columns(positions=frames.reshape(-1, 3)).partition(
                             [frames.shape[1]] * len(tc)))
        rec.log("world/robot/joints", rr.Points3D.from_fields(colors=[[40, 40, 40]], radii=[0.008],
                                                              labels=list(data.chain_frames), show_labels=False),
                static=True)

    err_views = []
    for ref, series in data.errors.items():
        for axis_i, axis in enumerate("xyz"):
            for path, t, names in _error_entities(ref, axis, series) if series else []:
                sl = analysis.decimate(len(t), MAX_SERIES_POINTS)
                scalars = np.column_stack([series[n].e[sl, axis_i] for n in names]) * 1e6
                rec.send_columns(path, indexes=[rr.TimeColumn("time", duration=t[sl])],
                                 columns=rr.Scalars.columns(scalars=scalars))
                rec.log(path, rr.SeriesLines(colors=[_rgb(colour(n)) for n in names],
                                             names=[data.traces[n].label for n in names],
                                             widths=[1.0] * len(names)), static=True)
            if series:
                err_views.append(rrb.TimeSeriesView(origin=f"/errors/{ref}/{axis}",
                                                    name=f"{axis} error vs {ref} (µm)"))

    sig_views = []
    tab10 = matplotlib.colormaps["tab10"]     # the streams figure's colours
    for panel in data.streams:
        if not panel.columns:
            continue
        sl = analysis.decimate(len(panel.t), MAX_SERIES_POINTS)
        t = panel.t[sl]
        values = np.column_stack([np.asarray(v[sl], dtype=float) for v in panel.columns.values()])
        finite = np.isfinite(values)
        labels = [f"{label} ({panel.unit})" for label in panel.columns]
        colours = [_rgb(matplotlib.colors.to_hex(tab10(k % 10))) for k in range(len(labels))]
        if np.all(finite.all(axis=1) | ~finite.any(axis=1)):
            # every row whole or wholly missing (a tracker dropout): one entity per stream,
            # the time column stored once
            ok = finite.all(axis=1)
            groups = [(f"signals/{_part(panel.key)}", ok, values[ok], labels, colours)]
        else:
            groups = [(f"signals/{_part(panel.key)}/{_part(label)}", finite[:, k], values[finite[:, k], k:k + 1],
                       [labels[k]], [colours[k]]) for k, label in enumerate(panel.columns)]
        for path, ok, v, names, rgb in groups:
            rec.send_columns(path, indexes=[rr.TimeColumn("time", duration=t[ok])],
                             columns=rr.Scalars.columns(scalars=v))
            rec.log(path, rr.SeriesLines(colors=rgb, names=names, widths=[1.0] * len(names)), static=True)
        sig_views.append(rrb.TimeSeriesView(origin=f"/signals/{_part(panel.key)}",
                                            name=f"{panel.key} ({panel.unit})"))
    for name, per in data.nis.items():
        for sensor, (t, v) in per.items():
            sl = analysis.decimate(len(t), MAX_SERIES_POINTS)
            path = f"nis/{_part(name)}/{_part(sensor)}"
            rec.send_columns(path, indexes=[rr.TimeColumn("time", duration=t[sl])],
                             columns=rr.Scalars.columns(scalars=v[sl]))
            rec.log(path, rr.SeriesPoints(colors=[_rgb(colour(name))], names=[f"{sensor}"],
                                          marker_sizes=[1.0]), static=True)
    if data.nis:
        sig_views.append(rrb.TimeSeriesView(origin="/nis", name="NIS per sensor"))

    right = [v for v in (rrb.Tabs(*err_views, name="errors") if err_views else None,
                         rrb.Tabs(*sig_views, name="signals") if sig_views else None) if v is not None]
    # The paths span centimetres, the arm a metre: one view framed on the paths alone, one
    # with the arm moving along them.
    eye = None
    if extent:
        box = np.vstack(extent)
        lo, hi = box.min(axis=0), box.max(axis=0)
        centre, size = (lo + hi) / 2, float(max(np.max(hi - lo), 0.01))
        # from above and a little in front (-y): the plane of the path, seen almost square on
        eye = rrb.EyeControls3D(position=centre + np.array([0.0, -0.6, 1.4]) * size, look_target=centre,
                                eye_up=[0.0, 0.0, 1.0])
    main = rrb.Tabs(
        rrb.Spatial3DView(origin="/world", contents=["+ /world/paths/**", "+ /world/tcp/**"],
                          name="TCP paths", eye_controls=eye),
        rrb.Spatial3DView(origin="/world", name="robot and paths"),
        name="3-D")
    layout = rrb.Horizontal(main, rrb.Vertical(*right), column_shares=[3, 2]) if right else main
    rec.send_blueprint(rrb.Blueprint(layout, rrb.TimePanel(timeline="time"), collapse_panels=False))
    return stream.read() or b""
