"""The reports as a person sees them: Debian's chromium, headless, driven by playwright.

Opens the run and campaign reports from disk (file://) and checks that each page loads
with no console error and no failed request, that every figure decodes, that the metrics
table shows the values of metrics.json (µm, two decimals) and that strings from the run
render as text, not markup. Skipped, saying why, only where chromium is not installed
(.ci/run installs it with apt).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fusionctl.report.synthetic import write_synthetic_campaign, write_synthetic_run
from fusionctl.stages.report import report_campaign, report_run

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]
XSS = "<script>alert(1)</script>"
IMG_XSS = "<img src=x onerror=alert(2)>"


def _chromium() -> str:
    exe = str(CHROMIUM) if CHROMIUM.is_file() else shutil.which("chromium")
    if not exe:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium); .ci/run installs it")
    return exe


@pytest.fixture(scope="module")
def browser():
    exe = _chromium()
    sync_api = pytest.importorskip("playwright.sync_api", reason="python playwright is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def unsafe_run(tmp_path_factory):
    """A run whose folder name, path, description and estimator label are markup."""
    root = tmp_path_factory.mktemp("browser")
    run = write_synthetic_run(root / IMG_XSS, path=XSS, description=f"rep {XSS}", seed=21,
                              estimators=("rpd", "fk", "ekf"), labels={"ekf": IMG_XSS})
    report_run(run)
    return run


def _open(browser, index: Path):
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    problems: list[str] = []
    dialogs: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in ("error", "warning")
            else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))

    def on_dialog(d):
        dialogs.append(d.message)
        d.dismiss()

    page.on("dialog", on_dialog)
    response = page.goto(index.resolve().as_uri(), wait_until="load")
    assert response is None or response.ok
    return page, problems, dialogs


def test_run_report_in_chromium(browser, unsafe_run):
    page, problems, dialogs = _open(browser, unsafe_run / "report" / "index.html")
    try:
        assert problems == []
        assert dialogs == []                                   # no injected script ran
        imgs = page.eval_on_selector_all("img", "els => els.map(e => [e.complete, e.naturalWidth, e.alt])")
        assert len(imgs) >= 8
        for complete, width, alt in imgs:
            assert complete and width > 0, alt
        # the metrics table holds metrics.json's values, formatted in µm with two decimals
        metrics = json.loads((unsafe_run / "evaluation" / "metrics.json").read_text())
        cells = page.eval_on_selector_all("table.metrics td[data-key]",
                                          "els => els.map(e => [e.dataset.key, e.textContent.trim()])")
        shown = dict(cells)
        n = 0
        for name, entry in metrics["estimators"].items():
            for block in ("axes", "truth"):
                for axis, stats in entry[block].items():
                    for m in ("rmse_m", "maxae_m", "std_m", "mean_m"):
                        assert shown[f"estimators.{name}.{block}.{axis}.{m}"] == f"{stats[m] * 1e6:.2f}"
                        n += 1
        assert n == len(cells) == 3 * 2 * 4 * 4
        # the unsafe strings are visible as text and created no element
        text = page.inner_text("body")
        assert XSS in text and IMG_XSS in text
        assert page.locator("h1").inner_text() == f"Run report: {IMG_XSS}"
        assert page.eval_on_selector_all("script", "els => els.length") == 0
        assert page.eval_on_selector_all("img[src='x']", "els => els.length") == 0
        # every in-page link resolves
        anchors = page.eval_on_selector_all("nav.toc a", "els => els.map(e => e.getAttribute('href'))")
        for a in anchors:
            assert page.locator(a).count() == 1, a
    finally:
        page.close()


def test_campaign_report_in_chromium(browser, tmp_path):
    write_synthetic_campaign(tmp_path, groups=(("triangle", 150.0),), reps=2,
                             failed={"triangle-150-rep3": f"ingest failed: {XSS}"})
    index = report_campaign(tmp_path, runs="all")
    page, problems, dialogs = _open(browser, index)
    try:
        assert problems == [] and dialogs == []
        imgs = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
        assert imgs and all(w > 0 for w in imgs)
        failed = page.locator("table.failed").inner_text()
        assert "triangle-150-rep3" in failed and XSS in failed
        # the run links open the run reports, which load cleanly too
        hrefs = page.eval_on_selector_all("table.runs a", "els => els.map(e => e.href)")
        assert len(hrefs) == 2
        sub = browser.new_page()
        errors: list[str] = []
        sub.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        sub.on("requestfailed", lambda r: errors.append(r.url))
        for h in hrefs:
            assert sub.goto(h).ok
            assert sub.locator("h1").inner_text().startswith("Run report:")
        assert errors == []
        sub.close()
    finally:
        page.close()


# --- layout at the common screen widths -------------------------------------------------------------

SIX = ("rpd", "fk-calibrated", "fk-nominal", "complementary", "ekf", "ekf-elastic")   # the demo's estimators
SMALLEST_FONT_PT = 6.5      # the smallest text in the figures (bar annotations, report.drawing)
MIN_TEXT_PX = 8.0           # what is still legible on screen


def _layout(page) -> dict:
    return page.evaluate("""() => ({
        page: [document.documentElement.scrollWidth, document.documentElement.clientWidth],
        boxes: [...document.querySelectorAll('div.wide')].map(d => [d.querySelector('table')?.className || '',
                                                                    d.scrollWidth, d.clientWidth]),
        tables: [...document.querySelectorAll('table')].map(t => [t.className,
                                                                  Math.ceil(t.getBoundingClientRect().right)]),
        figures: [...document.querySelectorAll('figure img')].map(i => [i.alt, i.naturalWidth,
                                                                        i.getBoundingClientRect().width]),
    })""")


def _assert_fits_and_legible(page, width: int) -> None:
    from fusionctl.report.drawing import DPI

    got = _layout(page)
    assert got["page"][0] <= got["page"][1], f"the page scrolls sideways at {width} px"
    for cls, scroll, client in got["boxes"]:
        assert scroll <= client, f"table {cls!r} is {scroll} px wide in a {client} px box at {width} px"
    for cls, right in got["tables"]:
        assert right <= width, f"table {cls!r} ends at {right} px at {width} px"
    assert got["figures"]
    for alt, natural, shown in got["figures"]:
        assert natural > 0, alt
        smallest = SMALLEST_FONT_PT * DPI / 72 * shown / natural
        assert smallest >= MIN_TEXT_PX, f"{alt!r}: shown at {shown:.0f} of {natural} px, text {smallest:.1f} px"


@pytest.fixture(scope="module")
def six_estimator_campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("layout")
    runs = write_synthetic_campaign(root, groups=(("triangle", 50.0), ("triangle", 150.0), ("iso", 150.0)),
                                    reps=2, estimators=SIX)
    run = runs[0]                               # corners on one run page: 20 per estimator
    metrics = json.loads((run / "evaluation" / "metrics.json").read_text())
    for k, e in enumerate(metrics["estimators"].values()):
        e["iso9283"]["corners"] = [{"point_m": [0.4, 0.1 * i, 0.3], "turn_deg": 90.0,
                                    "CR_m": (10 + i + k) * 1e-6, "CO_m": (5 + i) * 1e-6} for i in range(20)]
    (run / "evaluation" / "metrics.json").write_text(json.dumps(metrics))
    return report_campaign(root, runs="all"), run


@pytest.mark.parametrize("width", [1280, 1920])
def test_campaign_page_fits_with_six_estimators_and_shows_z(browser, six_estimator_campaign, width):
    index, _ = six_estimator_campaign
    page = browser.new_page(viewport={"width": width, "height": 1000})
    try:
        page.goto(index.resolve().as_uri(), wait_until="load")
        _assert_fits_and_legible(page, width)
        heads = page.eval_on_selector_all("table.runs thead th.est", "els => els.map(e => e.textContent.trim())")
        assert heads == list(SIX)
        z_rows = page.eval_on_selector_all("table.std tr[data-axis='z'] td:first-child",
                                           "els => els.map(e => e.textContent.trim())")
        assert z_rows and all(t == "z (not in the paper)" for t in z_rows)
        captions = page.eval_on_selector_all("#groups figcaption", "els => els.map(e => e.textContent)")
        assert captions and all("z is not in the paper" in c for c in captions)
    finally:
        page.close()


@pytest.mark.parametrize("width", [1280, 1920])
def test_run_page_fits_and_the_corner_table_is_summarised(browser, six_estimator_campaign, width):
    _, run = six_estimator_campaign
    page = browser.new_page(viewport={"width": width, "height": 1000})
    try:
        page.goto((run / "report" / "index.html").resolve().as_uri(), wait_until="load")
        _assert_fits_and_legible(page, width)
        summary = page.eval_on_selector_all("table.iso-corners-summary tbody tr",
                                            "els => els.map(e => [...e.cells].map(c => c.textContent.trim()))")
        assert len(summary) == len(SIX)
        first = summary[0]                        # rpd: CR 10..29 um, CO 5..24 um over 20 corners
        assert first[1:] == ["20", "19.50", "29.00", "14.50", "24.00"]
        detail = page.locator("details.corners")
        assert detail.count() == 1 and not detail.evaluate("d => d.open")
        assert not page.locator("table.iso-corners").is_visible()      # collapsed until asked for
        detail.locator("summary").click()
        assert page.locator("table.iso-corners").is_visible()
        assert page.locator("table.iso-corners tbody tr").count() == 20 * len(SIX)
        _assert_fits_and_legible(page, width)
    finally:
        page.close()
