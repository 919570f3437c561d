"""The CLI's progress drawers: each turns ProgressEvents into the stderr text the commands print."""

from __future__ import annotations

import io

from fusionctl.cli._progress import (CampaignBar, CampaignLog, campaign_progress, report_progress, run_notes,
                                     simulate_progress, stage_line)
from fusionctl.progress import ProgressEvent, emit, say_to


def test_emit_and_say_to_send_events_only_when_there_is_a_receiver():
    got: list[ProgressEvent] = []
    emit(None, "ingest", "note", message="ignored")
    say_to(None, "ingest")("ignored too")
    emit(got.append, "report", done=1, total=2, item="r1")
    say_to(got.append, "align")("resampling at 100 Hz")
    assert got == [ProgressEvent("report", "step", 1, 2, "r1"),
                   ProgressEvent("align", "note", message="resampling at 100 Hz")]


def test_campaign_log_prints_finished_stages_once_and_notes():
    out = io.StringIO()
    draw = CampaignLog(out)
    draw(ProgressEvent("ingest", "state", item="r1", status="pending"))
    draw(ProgressEvent("ingest", "state", item="r1", status="running"))
    draw(ProgressEvent("ingest", "state", item="r1", status="computed", seconds=3.25))
    draw(ProgressEvent("ingest", "state", item="r1", status="computed", seconds=3.25))
    draw(ProgressEvent("campaign-report", "state", item="", status="skipped"))
    draw(ProgressEvent("copy-in", "note", item="r2", message="copied"))
    assert out.getvalue().splitlines() == [stage_line("computed", "ingest", "r1", 3.25),
                                           stage_line("up-to-date", "campaign-report", None, 0.0), "copied"]
    assert stage_line("computed", "ingest", "r1", 3.25).split() == ["computed", "ingest", "r1", "3.2", "s"]


def test_campaign_bar_counts_failed_stages_and_ends_its_line():
    out = io.StringIO()
    bar = CampaignBar(out, min_interval_s=0.0)
    bar(ProgressEvent("ingest", "state", item="r1", status="pending"))
    bar(ProgressEvent("evaluate", "state", item="r1", status="pending"))
    bar(ProgressEvent("campaign", "start", total=2, message="lab"))
    bar(ProgressEvent("ingest", "state", item="r1", status="failed"))
    bar(ProgressEvent("evaluate", "state", item="r1", status="blocked"))
    assert "lab | [####################] | runs 1/1 | stages 2/2 | 2 failed" in bar.line()
    bar.close()
    assert out.getvalue().endswith("\x1b[K\n")


def test_campaign_progress_picks_the_bar_for_a_terminal():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    assert isinstance(campaign_progress(Tty()), CampaignBar)
    assert isinstance(campaign_progress(io.StringIO()), CampaignLog)


def test_report_simulate_and_run_note_lines(capsys):
    report_progress()(ProgressEvent("report", done=1, total=3, item="r1"))
    simulate_progress()(ProgressEvent("simulate", done=2, total=4, item="triangle_f150_r01"))
    notes = run_notes("/data/runs/r7")
    notes(ProgressEvent("ingest", "note", message="reading rtde"))
    notes(ProgressEvent("ingest", "tick"))
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "report r1 (1/3)"                       # stderr is not a terminal here
    assert err[1].startswith("simulated triangle_f150_r01 (2/4, ") and err[1].endswith(" s)")
    assert err[2:] == ["  r7: reading rtde"]
