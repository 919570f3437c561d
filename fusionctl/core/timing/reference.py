"""The robot's TCP motion on a uniform grid of the reference clock: what the devices are compared with.

``ReferenceMotion`` holds it (s relative to ``base_ns``, m, rotation matrices);
``poses_on_grid`` builds it block by block from a callable that yields the poses of the
valid robot samples, so memory stays that of the grid (the stage reads the robot table:
fusionctl.stages.align.reference_motion). Arrays only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.resample import GAP_FACTOR, coverage, median_period
from fusionctl.core.timing.conditioning import lowpass

POSE_BLOCK = 1 << 16  # robot samples per block when the poses are put on the grid (memory)
TCP_CORRECTION_M = 0.01          # an RPD TCP further than this from FK's tool frame is corrected
TCP_CORRECTION_RAD = np.deg2rad(3.0)

@dataclass
class ReferenceMotion:
    """The robot's TCP on a uniform grid of the reference clock (s, relative to ``base_ns``)."""

    t: np.ndarray
    p_tool: np.ndarray      # (M, 3) m in base
    R_tool: np.ndarray      # (M, 3, 3)
    valid: np.ndarray       # grid points covered by robot samples
    base_ns: int
    source: str             # "rpd" or "fk"
    frames: dict[str, np.ndarray]  # T_tool_<frame> (4x4), constant
    note: str = ""
    _tool_speed: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def fs(self) -> float:
        return 1.0 / (self.t[1] - self.t[0])

    def origin(self, name: str) -> np.ndarray:
        """Origin (M, 3) of a tool frame in base."""
        return self.p_tool + self.R_tool @ self.frames[name][:3, 3]

    def frame(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Origin (M, 3) and rotation (M, 3, 3) of a tool frame in base."""
        return self.origin(name), self.R_tool @ self.frames[name][:3, :3]

    def tool_speed(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP speed (m/s, 5 Hz low-pass) on the grid and where it is valid; computed once."""
        if self._tool_speed is None:
            v, ok = self.lowpassed(self.p_tool, 5.0, derivative=1)
            self._tool_speed = (speed(v), ok)
        return self._tool_speed

    def lowpassed(self, y: np.ndarray, cutoff_hz: float, derivative: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Zero-phase low-pass (of a derivative) on the grid; edges and robot gaps masked."""
        out, _ = lowpass(self.t, y, np.ones(self.t.size, bool), cutoff_hz, derivative=derivative, trim=False)
        return out, self.filtered_valid(cutoff_hz)

    def filtered_valid(self, cutoff_hz: float) -> np.ndarray:
        """Where a low-pass at ``cutoff_hz`` is valid: away from the edges and the robot's gaps."""
        edge = int(math.ceil(self.fs / cutoff_hz))
        ok = self.valid.copy()
        if (~ok).any():
            ok &= np.convolve((~self.valid).astype(float), np.ones(2 * edge + 1), mode="same") == 0
        ok[:edge] = False
        ok[-edge:] = False
        return ok


def fk_tcp_offset(kin: RobotKinematics, q: np.ndarray, p: np.ndarray, R: np.ndarray
                  ) -> tuple[np.ndarray, float, np.ndarray]:
    """Where FK of joint angles ``q`` (n, 6) [rad] puts the tool frame, seen from the
    controller's TCP (positions ``p`` (n, 3) [m], rotations ``R`` (n, 3, 3)): the median
    translation (3,) [m] in the TCP frame, the median rotation angle [rad] and the mean rotation."""
    T_fk = kin.poses(q, "tool")
    T_rpd = np.zeros_like(T_fk)
    T_rpd[:, :3, :3], T_rpd[:, :3, 3], T_rpd[:, 3, 3] = R, p, 1.0
    rel = np.linalg.inv(T_rpd) @ T_fk
    rot = Rotation.from_matrix(rel[:, :3, :3])
    return np.median(rel[:, :3, 3], axis=0), float(np.median(rot.magnitude())), rot.mean().as_matrix()


def tool_frames(kin: RobotKinematics) -> dict[str, np.ndarray]:
    """T_tool_<frame> (4x4) of the tool's imu, smr and optical frames that exist, and "tool"."""
    q0 = np.zeros(6)
    inv0 = np.linalg.inv(kin.pose(q0, "tool"))
    frames = {}
    for name in ["imu", "smr", *kin.optical_names]:
        if kin.model.existFrame(name):
            frames[name] = inv0 @ kin.pose(q0, name)
    frames["tool"] = np.eye(4)
    return frames


def rpd_poses(pose: np.ndarray, correction: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(p (n, 3) m, R (n, 3, 3)) of UR TCP poses (n, 6: x, y, z m, rotation vector rad), moved by
    ``correction`` (d (3,) m in the TCP frame, R_m) onto the tool frame when given."""
    p, R = pose[:, :3], Rotation.from_rotvec(pose[:, 3:]).as_matrix()
    if correction is not None:
        d, Rm = correction
        p = p + R @ d
        R = R @ Rm
    return p, R


def tcp_correction(kin: RobotKinematics, q: np.ndarray, p: np.ndarray, R: np.ndarray
                   ) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
    """Does the controller's TCP (``p``, ``R`` at joint angles ``q``) match the tool's? (Labs
    often leave it at the flange.) (correction for ``rpd_poses`` or None, a note saying so)."""
    d, ang, R_mean = fk_tcp_offset(kin, q, p, R)
    if np.linalg.norm(d) > TCP_CORRECTION_M or ang > TCP_CORRECTION_RAD:
        return (d, R_mean), (f"actual_TCP_pose is not the tool's TCP (it is {1e3 * np.linalg.norm(d):.1f} mm, "
                             f"{np.rad2deg(ang):.1f} deg away); corrected with FK")
    return None, ""


def poses_on_grid(t: np.ndarray, valid_poses: Callable[[int, int], tuple[np.ndarray, np.ndarray]]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The poses of robot samples at sorted times ``t`` (s) on a uniform grid at their median rate.

    ``valid_poses(a, b)`` returns (p (b-a, 3), R (b-a, 3, 3)) of samples a..b-1; it is called
    block by block. Returns (grid, p, R, covered): short RTDE drop-outs are bridged, longer
    gaps are not covered.
    """
    period = median_period(t)
    grid = t[0] + period * np.arange(int(np.floor((t[-1] - t[0]) / period)) + 1)
    # small RTDE drop-outs (a few packets) are bridged for the prediction; long gaps are masked
    cov, _ = coverage(t, grid, max(GAP_FACTOR * period, 0.02))
    pg = np.empty((grid.size, 3))
    Rg = np.empty((grid.size, 3, 3))
    for g0 in range(0, grid.size, POSE_BLOCK):
        g = grid[g0:g0 + POSE_BLOCK]
        # the samples around this piece of the grid (np.interp picks the same pair of samples)
        a = max(int(np.searchsorted(t, g[0], side="right")) - 2, 0)
        b = min(int(np.searchsorted(t, g[-1], side="left")) + 2, t.size)
        p, R = valid_poses(a, b)
        for i in range(3):
            pg[g0:g0 + g.size, i] = np.interp(g, t[a:b], p[:, i])
            for j in range(3):
                Rg[g0:g0 + g.size, i, j] = np.interp(g, t[a:b], R[:, i, j])
    return grid, pg, Rg, cov


def speed(v: np.ndarray) -> np.ndarray:
    """Row norms of (N, 3) vectors."""
    return np.sqrt((v * v).sum(axis=1))
