"""Write the reader corpus of this folder (deterministic; run from anywhere).

    python tests/bad_inputs/readers/make_corpus.py

Each file is what a lab's tool actually produces when something went wrong: cut off,
another delimiter, mixed line endings, a header of another firmware, missing columns,
NaN runs, time going back or repeating, counters that wrap, empty, binary. cases.toml
says which device reads each file and what must happen. (Units off by 1000 need a run
with motion to show: tests/hardening/test_bad_inputs_readers.py makes those from the golden
campaign's triangle; ROS 2 bags are written there too, with rosbags' writer.)
The files are checked in; this script documents how they were made. The cases of
tests/bad_inputs/ (one folder up, the ingest engineer's) are not repeated here.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

HERE = Path(__file__).parent

RTDE_NAMES = ["timestamp"] + [f"actual_q_{i}" for i in range(6)] + [f"actual_qd_{i}" for i in range(6)]
XSENS_HEAD = ("// Start Time: Unknown\n// Update Rate: 100.0Hz\n// Filter Profile: general (39.1)\n"
              "// Firmware Version: 1.8.2\n")
XSENS_COLS = ["PacketCounter", "SampleTimeFine", "Acc_X", "Acc_Y", "Acc_Z", "Gyr_X", "Gyr_Y", "Gyr_Z"]
OPTICAL_HEAD = "# device: 2 x SICK Speetec 1D\n# rate_hz: 490\n"
TRACKER_HEAD = "# device: laser tracker\n# units: s, mm\n"


def rtde_rows(n: int = 20, t0: float = 71.832, dt: float = 0.002) -> list[list[str]]:
    """Official-client style rows: Python repr floats, a slowly moving arm at 500 Hz."""
    rows = []
    for k in range(n):
        q = [-1.6 + 0.001 * k, -1.72, -2.2 + 0.0005 * k, -0.8, 1.59, -0.03]
        qd = [0.5, 0.0, 0.25, 0.0, 0.0, -0.0]
        rows.append([repr(round(t0 + dt * k, 6))] + [repr(v) for v in q] + [repr(v) for v in qd])
    return rows


def rtde_text(rows: list[list[str]], names: list[str] = RTDE_NAMES, sep: str = " ", end: str = "\r\r\n") -> str:
    return end.join([sep.join(names)] + [sep.join(r) for r in rows]) + end


def xsens_rows(n: int = 20, counter0: int = 39267, stf0: int = 1844830168) -> list[list[str]]:
    rows = []
    for k in range(n):
        rows.append([f"{(counter0 + k) % 65536:05d}", str((stf0 + 100 * k) % (1 << 32)),
                     f"{-0.008605 + 0.001 * math.sin(k):.6f}", "0.078380", "-9.819939",
                     "0.000151", "0.000125", "-0.000231"])
    return rows


def xsens_text(rows: list[list[str]], head: str = XSENS_HEAD, cols: list[str] = XSENS_COLS,
               sep: str = "\t", end: str = "\n") -> str:
    return head.replace("\n", end) + end.join([sep.join(cols)] + [sep.join(r) for r in rows]) + end


def optical_rows(n: int = 20) -> list[list[str]]:
    """490 Hz DAQ rows: sensor 1 moving at 0.15 m/s, sensor 2 at rest (integer micrometres)."""
    return [[f"{184479.280944 + k / 490:.6f}", str(round(150_000 * k / 490)), str(k % 2)] for k in range(n)]


def optical_text(rows, names=("time_s", "distance1_um", "distance2_um"), sep=",", end="\n") -> str:
    return OPTICAL_HEAD.replace("\n", end) + end.join([sep.join(names)] + [sep.join(r) for r in rows]) + end


def tracker_rows(n: int = 20) -> list[list[str]]:
    """490 Hz SMR positions in mm, several metres from the tracker."""
    return [[f"{184482.734772 + k / 490:.6f}", f"{2220.6005 + 0.3 * k:.4f}", "2514.9661", "506.0325"]
            for k in range(n)]


def tracker_text(rows, names=("Time [s]", "X [mm]", "Y [mm]", "Z [mm]"), sep=";", end="\n") -> str:
    return TRACKER_HEAD.replace("\n", end) + end.join([sep.join(names)] + [sep.join(r) for r in rows]) + end


def write(name: str, text: str | bytes) -> None:
    (HERE / name).write_bytes(text if isinstance(text, bytes) else text.encode())


def main() -> None:
    rng = random.Random(8)

    # --- RTDE (robot) -----------------------------------------------------------------------
    rows = rtde_rows()
    write("rtde_ok.csv", rtde_text(rows))                                 # the reference the others break
    # rows written with commas under a space-delimited header (a script that "fixed" the file)
    write("rtde_comma_rows.csv", rtde_text(rows[:3]) + "".join(",".join(r) + "\r\r\n" for r in rows[3:]))
    # a semicolon export from a spreadsheet: header and rows, decimal points kept
    write("rtde_semicolon.csv", rtde_text(rows, sep=";", end="\n"))
    # \r\r\n, \r\n and \n mixed (the file was appended to on another system)
    ends = ["\r\r\n", "\r\n", "\n"]
    write("rtde_mixed_line_endings.csv",
          "".join(" ".join(r) + ends[i % 3] for i, r in enumerate([RTDE_NAMES] + rows)))
    # a CB-series RTDE client that wrote the header without the 'timestamp' column name
    write("rtde_no_timestamp_header.csv", rtde_text([r[1:] for r in rows], RTDE_NAMES[1:]))
    # an 'inf' cell (a driver that lost the encoder)
    inf = [r[:] for r in rows]
    inf[7][4] = "inf"                                                      # line 9, actual_q_3
    write("rtde_inf.csv", rtde_text(inf))
    # a UTF-8 byte order mark before the header (saved by a Windows editor)
    write("rtde_bom.csv", b"\xef\xbb\xbf" + rtde_text(rows).encode())
    # UTF-16 (saved as "Unicode" by a Windows editor)
    write("rtde_utf16.csv", rtde_text(rows).encode("utf-16"))
    # a valid start, then binary garbage past the first 64 KiB (a disk that filled up)
    long = rtde_rows(900)
    text = rtde_text(long).encode()
    cut = text.index(b"\r\r\n", 66_000) + 3
    garbage = bytes(rng.randrange(256) for _ in range(512))
    write("rtde_garbage_after_64k.csv", text[:cut] + garbage + b"\r\r\n")
    garbage_line = text[:cut].count(b"\n") + 1
    print(f"rtde_garbage_after_64k.csv: the garbage starts on line {garbage_line}")
    # a time stamp written as a date-time string
    dt = [r[:] for r in rows]
    dt[5][0] = "2024-05-02T10:15:01.842"                                   # line 7
    write("rtde_datetime_cell.csv", rtde_text(dt))
    # the same row written twice in a row, then the controller clock jumped back (restart)
    restart = rows[:10] + [[repr(round(0.002 * k, 6))] + r[1:] for k, r in enumerate(rows[10:])]
    write("rtde_clock_restart.csv", rtde_text(restart))                     # line 12 goes back

    # --- Xsens (imu) ----------------------------------------------------------------------
    xr = xsens_rows()
    write("xsens_ok.txt", xsens_text(xr))
    write("xsens_empty.txt", b"")
    write("xsens_header_only.txt", xsens_text([]))
    write("xsens_truncated.txt", xsens_text(xr)[:-30])                    # the last line cut mid-number
    # CRLF header (MT Manager on Windows) with LF data appended by a script
    write("xsens_mixed_line_endings.txt", xsens_text(xr[:10], end="\r\n") + xsens_text(xr[10:], head="", cols=[])[1:])
    # an export of MT Manager 2019 (MT Software Suite 4.9): '// Sample rate', 'Acc_X' renamed 'AccX'
    head19 = "// MT Manager version: 2019.0.0\n// Sample rate: 100Hz\n// Scenario: General\n"
    write("xsens_other_firmware_names.txt",
          xsens_text(xr, head=head19, cols=["PacketCounter", "SampleTimeFine", "AccX", "AccY", "AccZ",
                                            "GyrX", "GyrY", "GyrZ"]))
    # the header tab-delimited, the rows with spaces (a text editor replaced tabs)
    write("xsens_spaces_in_rows.txt", XSENS_HEAD + "\t".join(XSENS_COLS) + "\n"
          + "".join(" ".join(r) + "\n" for r in xr))
    # SampleTimeFine goes back
    back = [r[:] for r in xr]
    back[12][1] = str(int(back[12][1]) - 5000)                              # line 18
    write("xsens_sample_time_backwards.txt", xsens_text(back))
    # a counter that wraps (65535 -> 0) and a SampleTimeFine that wraps (2^32 -> 0): both recoverable
    write("xsens_wraps.txt", xsens_text(xsens_rows(counter0=65530, stf0=(1 << 32) - 500)))
    # the same packet counter twice with different values (two devices merged into one file)
    twice = [r[:] for r in xr]
    twice[8][0], twice[8][1] = twice[7][0], twice[7][1]                    # line 14 repeats line 13's time
    write("xsens_counter_repeat.txt", xsens_text(twice))

    # --- optical DAQ --------------------------------------------------------------------------
    orows = optical_rows()
    write("optical_ok.csv", optical_text(orows))
    write("optical_empty.csv", b"")
    write("optical_header_only.csv", optical_text([]))
    write("optical_truncated.csv", optical_text(orows)[:-4])
    write("optical_semicolon.csv", optical_text(orows, sep=";"))           # another DAQ template: fine
    write("optical_mixed_line_endings.csv",
          OPTICAL_HEAD + "time_s,distance1_um,distance2_um\r\n"
          + "".join(",".join(r) + ("\r\n" if k % 2 else "\n") for k, r in enumerate(orows)))
    write("optical_no_distance.csv", optical_text([r[:1] for r in orows], names=("time_s",)))
    nan = [r[:] for r in orows]
    for i in range(6, 10):
        nan[i][1] = "NaN"                                                  # lines 10-13, distance1_um
    write("optical_nan_run.csv", optical_text(nan))
    back = [r[:] for r in orows]
    back[9][0] = back[4][0]                                                # line 13 goes back to line 8's time
    write("optical_time_backwards.csv", optical_text(back))
    write("optical_binary.csv", OPTICAL_HEAD.encode() + bytes(rng.randrange(1, 256) for _ in range(1024)))

    # --- tracker ------------------------------------------------------------------------------
    trows = tracker_rows()
    write("tracker_ok.csv", tracker_text(trows))
    write("tracker_empty.csv", b"")
    write("tracker_header_only.csv", tracker_text([]))
    write("tracker_truncated.csv", tracker_text(trows)[:-5])
    write("tracker_comma.csv", tracker_text(trows, sep=","))               # another export template: fine
    write("tracker_mixed_line_endings.csv", tracker_text(trows[:10], end="\r\n") + "".join(
        ";".join(r) + "\n" for r in trows[10:]))
    write("tracker_no_z.csv", tracker_text([r[:3] for r in trows], names=("Time [s]", "X [mm]", "Y [mm]")))
    nan = [r[:] for r in trows]
    for i in range(4, 7):
        nan[i][2] = "NaN"                                                  # lines 8-10, Y [mm] only
    write("tracker_nan_y_only.csv", tracker_text(nan))
    rep = [r[:] for r in trows]
    rep[6][0] = rep[5][0]                                                  # line 10 repeats line 9's time
    write("tracker_time_repeat.csv", tracker_text(rep))
    back = [r[:] for r in trows]
    back[11][0] = back[3][0]                                               # line 15 goes back
    write("tracker_time_backwards.csv", tracker_text(back))
    # a point export without a time column and no rate given
    write("tracker_points_no_rate.txt", "".join(f"P{k} {r[1]} {r[2]} {r[3]}\n" for k, r in enumerate(trows)))
    write("tracker_binary.csv", bytes(rng.randrange(256) for _ in range(1024)))

    # --- issue 14: errors without a line, tracebacks, and glitches read as data -------------------
    big = [r[:] for r in rows]
    big[4][0] = "1e12"                                                     # line 6: beyond int64 ns
    write("rtde_timestamp_huge.csv", rtde_text(big))
    nan_t = [r[:] for r in rows]
    nan_t[4][0] = "nan"                                                    # line 6
    write("rtde_timestamp_nan.csv", rtde_text(nan_t))
    write("rtde_one_row.csv", rtde_text(rows[:1]))
    huge_q = [r[:] for r in rows]
    huge_q[3][2] = "1e+308"                                                # line 5, actual_q_1
    write("rtde_q_huge.csv", rtde_text(huge_q))
    inf_qd = [r[:] for r in rows]
    inf_qd[6][9] = "inf"                                                   # line 8, actual_qd_2 (optional)
    write("rtde_qd_inf.csv", rtde_text(inf_qd))
    write("xsens_rate_not_a_number.txt", xsens_text(xr, head=XSENS_HEAD.replace("100.0Hz", "1.2.3Hz")))
    huge_acc = [r[:] for r in xr]
    huge_acc[6][2] = "1e+308"                                              # line 12, Acc_X
    write("xsens_acc_huge.txt", xsens_text(huge_acc))
    # PacketCounter restarts from 0 at line 16 (device reset) while SampleTimeFine runs on
    reset = [[f"{k:05d}" if i >= 10 else r[0]] + r[1:] for i, (k, r) in enumerate(zip(range(-10, 10), xr))]
    write("xsens_counter_reset.txt", xsens_text(reset))
    write("xsens_counter_reset_no_stf.txt", xsens_text([r[:1] + r[2:] for r in reset],
                                                       cols=XSENS_COLS[:1] + XSENS_COLS[2:]))
    huge_d = [r[:] for r in orows]
    huge_d[9][1] = "1e300"                                                 # line 14, distance1_um
    write("optical_distance_huge.csv", optical_text(huge_d))


if __name__ == "__main__":
    main()
