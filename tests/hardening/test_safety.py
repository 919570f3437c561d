"""Safety: reports escape what they show, config paths cannot reach outside, input data is never
unpickled or evaluated, and a plugin that raises, exits or crashes is contained and named.

The runs are copies of the golden campaign's triangle (conftest.py ``golden_campaign``),
processed by the real stages through the CLI.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import sys
import textwrap
from html.parser import HTMLParser
from pathlib import Path

import pytest
from tests.support.golden import SCORED_RUN
from click.testing import CliRunner

import fusionctl.estimators as est
from fusionctl import registry as fusionctl_registry
from fusionctl.cli import cli
from fusionctl.errors import DataError

REPO = Path(__file__).resolve().parents[2]
XSS = "<script>alert(1)</script>"
IMG = "<img src=x onerror=alert(2)>"       # a valid folder name on Linux
ATTR = "<b onmouseover=alert(3)>"          # ditto, in a raw file name

PLUGINS = '''
"""Test estimators: a free-text config, one that raises, one that exits, one that kills its process,
one that never returns."""
import os
from dataclasses import dataclass
from fusionctl.estimators import Estimate, Estimator, param

TCP = ("actual_TCP_pose_0", "actual_TCP_pose_1", "actual_TCP_pose_2")


class Noted(Estimator):
    name = "noted"
    version = "1"
    requires = ("robot",)

    @dataclass(frozen=True)
    class Config:
        note: str = param("", doc="free text a lab writes, shown in the report")

    def run(self, aligned, robot, config):
        return Estimate(t_ns=aligned.t_ns("robot"), xyz=aligned.columns("robot", TCP),
                        info={"note": config.note})


class Boom(Estimator):
    name = "boom"
    version = "1"
    requires = ("robot",)

    def run(self, aligned, robot, config):
        raise RuntimeError("the model diverged <script>alert(1)</script>")


class Exits(Estimator):
    name = "exits"
    version = "1"
    requires = ("robot",)

    def run(self, aligned, robot, config):
        raise SystemExit(0)


class Crash(Estimator):
    name = "crash"
    version = "1"
    requires = ("robot",)

    def run(self, aligned, robot, config):
        os._exit(3)                      # what a segfault in native code does to the process


class Sleeps(Estimator):
    name = "sleeps"
    version = "1"
    requires = ("robot",)

    def run(self, aligned, robot, config):
        import time
        while True:                      # a plugin that hangs (a deadlock, a wait for a device)
            time.sleep(3600)


class HoldsGil(Estimator):
    name = "holds-gil"
    version = "1"
    requires = ("robot",)

    def run(self, aligned, robot, config):
        import ctypes
        ctypes.PyDLL(None).sleep(600)    # native code that never releases the GIL
'''
PLUGIN_NAMES = {"noted": "Noted", "boom": "Boom", "exits": "Exits", "crash": "Crash", "sleeps": "Sleeps",
                "holds-gil": "HoldsGil"}


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory) -> Path:
    """An installed distribution of the test estimators: a module plus its .dist-info with
    entry points, so that spawned campaign workers find it through PYTHONPATH."""
    d = tmp_path_factory.mktemp("site")
    (d / "fusionctl_safety_plugins.py").write_text(PLUGINS)
    info = d / "fusionctl_safety_plugins-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fusionctl-safety-plugins\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[fusionctl.estimators]\n" + "".join(
        f"{n} = fusionctl_safety_plugins:{c}\n" for n, c in PLUGIN_NAMES.items()))
    return d


@pytest.fixture(scope="module")
def plugins(plugin_dir):
    """The test estimators installed, in this process and in any process it spawns."""
    from fusionctl.campaign import plugins as cplugins

    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(plugin_dir))
        mp.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(plugin_dir), os.environ.get("PYTHONPATH")])))
        fusionctl_registry.refresh()
        cplugins.plugin_identity.cache_clear()
        assert {"noted", "boom", "exits", "crash"} <= set(est.registry().names())
        yield
    fusionctl_registry.refresh()
    cplugins.plugin_identity.cache_clear()
    sys.modules.pop("fusionctl_safety_plugins", None)


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def copy_run(golden_campaign: Path, dest: Path, *, derived: bool = False) -> Path:
    """The golden triangle as recorded (run.toml, raw/, truth), or with its ingest outputs too."""
    src = golden_campaign / SCORED_RUN
    keep = {"run.toml", "raw", "truth"} | ({"streams", "aligned", "timing.json"} if derived else set())
    dest.mkdir(parents=True)
    for p in src.iterdir():
        if p.name in keep:
            (shutil.copytree if p.is_dir() else shutil.copy2)(p, dest / p.name)
    return dest


def listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


# --------------------------------------------------------------------------- report escaping

class _Tags(HTMLParser):
    """Every start tag and its attributes, as a browser's parser would see them."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def _check_inert(html: str) -> None:
    """No script element, no event-handler attribute anywhere: nothing in the page can run."""
    p = _Tags()
    p.feed(html)
    assert [t for t, _ in p.tags if t == "script"] == []
    handlers = [(t, a) for t, attrs in p.tags for a in attrs if a.lower().startswith("on")]
    assert handlers == []
    for raw in (XSS, IMG, ATTR):
        assert raw not in html


@pytest.fixture(scope="module")
def markup_run(golden_campaign, tmp_path_factory, plugins):
    """A real run whose folder, description, path, raw file name and an estimator's config are markup."""
    root = tmp_path_factory.mktemp("markup")
    run = copy_run(golden_campaign, root / IMG)
    tracker = run / "raw" / f"tracker{ATTR}.csv"
    (run / "raw" / "tracker.csv").rename(tracker)
    doc = (run / "run.toml").read_text()
    doc = doc.replace('file = "raw/tracker.csv"', f'file = "raw/{tracker.name}"')
    doc = doc.replace('path = "triangle"', f'path = "triangle {IMG}"')   # a "/": see ..._of_a_run_path_with_a_slash
    doc = re.sub(r"(?m)^description = .*$", f"description = {json.dumps('rep ' + XSS)}", doc, count=1)
    (run / "run.toml").write_text(doc)
    steps = [("ingest", run), ("run", run, "-e", "rpd", "-e", "noted", "--set", f"noted.note={XSS}"),
             ("evaluate", run, "--mode", "self"), ("report", run), ("report", root, "--runs", "none")]
    for s in steps:
        r = invoke(*s)
        assert r.exit_code == 0, (s[0], r.output)
    return root, run


def test_run_report_escapes_run_names_paths_descriptions_files_and_configs(markup_run):
    _, run = markup_run
    html = (run / "report" / "index.html").read_text(encoding="utf-8")
    _check_inert(html)
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html                 # the description, the config
    assert "&lt;img src=x onerror=alert(2)&gt;" in html                    # the run folder, its path
    assert "&lt;b onmouseover=alert(3)&gt;" in html                        # the raw file
    meta = json.loads((run / "evaluation" / "metrics.json").read_text())
    assert sorted(meta["estimators"]) == ["noted", "rpd"]                  # both were scored and shown


def test_campaign_report_escapes_run_names(markup_run):
    root, _ = markup_run
    html = (root / "report" / "index.html").read_text(encoding="utf-8")
    _check_inert(html)
    assert "&lt;img src=x onerror=alert(2)&gt;" in html


def test_campaign_report_of_a_run_path_with_a_slash(markup_run, tmp_path):
    root, run = markup_run
    copy = tmp_path / "campaign"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("report"))
    (r,) = [p for p in copy.iterdir() if p.is_dir()]
    doc = (r / "run.toml").read_text().replace(f'path = "triangle {IMG}"', 'path = "lab/triangle"')
    (r / "run.toml").write_text(doc)
    (r / "evaluation" / "metrics.json").write_text(
        (r / "evaluation" / "metrics.json").read_text().replace(f'"triangle {IMG}"', '"lab/triangle"'))
    res = invoke("report", copy, "--runs", "none")
    assert res.exit_code == 0, res.output
    assert all(p.parent == copy / "report" / "figures" for p in (copy / "report").rglob("*.png"))
    html = (copy / "report" / "index.html").read_text(encoding="utf-8")
    assert "lab/triangle at 150 mm/s" in html                                # the real name is shown
    links = re.findall(r'href="(figures/[^"]+\.png)"', html)
    assert "figures/overview.png" in links and any(link.startswith("figures/bars_lab-triangle@150-")
                                                   for link in links)
    assert all((copy / "report" / link).is_file() for link in links)


def test_figure_file_names_are_safe_and_distinct():
    from fusionctl.report.aggregate import file_slug

    names = ["lab/triangle@150", "lab-triangle@150", "lab triangle@150", "lab\\triangle@150", "../../x",
             ".hidden", "/", "", IMG]
    slugs = [file_slug(n) for n in names]
    assert len(set(slugs)) == len(names)                                    # no two collide
    assert all(re.fullmatch(r"[A-Za-z0-9_@-][A-Za-z0-9._@-]*", s) for s in slugs), slugs
    assert slugs[0].startswith("lab-triangle@150-") and file_slug(names[0]) == slugs[0]   # stable


# --------------------------------------------------------------------------- paths in configs

@pytest.mark.parametrize("target", ["../outside.csv", "raw/../../outside.csv", "{outside}", "raw/link.csv"])
def test_run_toml_device_paths_cannot_leave_the_run(golden_campaign, tmp_path, target):
    outside = tmp_path / "outside.csv"
    shutil.copy2(golden_campaign / SCORED_RUN / "raw" / "tracker.csv", outside)
    run = copy_run(golden_campaign, tmp_path / "run")
    (run / "raw" / "link.csv").symlink_to(outside)          # a link inside raw/ to a file outside
    doc = (run / "run.toml").read_text().replace('file = "raw/tracker.csv"',
                                                f'file = "{target.format(outside=outside)}"')
    (run / "run.toml").write_text(doc)
    before, outside_bytes = listing(tmp_path), outside.read_bytes()
    res = invoke("ingest", run)
    assert res.exit_code == 2, res.output
    assert "key 'devices.tracker.file'" in res.stderr and "inside the run directory" in res.stderr
    assert listing(tmp_path) == before and outside.read_bytes() == outside_bytes


@pytest.fixture(scope="module")
def ingested(golden_campaign, tmp_path_factory) -> Path:
    return copy_run(golden_campaign, tmp_path_factory.mktemp("ingested") / "run", derived=True)


@pytest.mark.parametrize("label", ["../../evil", "/tmp/evil", "a/b", "..", ".hidden", "x\nmetrics"])
def test_estimate_labels_cannot_name_a_path(ingested, label):
    before = listing(ingested.parent)
    res = invoke("run", ingested, "-e", "rpd", "--label", label)
    assert res.exit_code == 2 and "must be a file name" in res.stderr, res.output
    assert listing(ingested.parent) == before


@pytest.mark.parametrize("where, value", [("name", "../evil"), ("label", "../../evil"), ("label", "/abs"),
                                          ("label", "sub/dir")])
def test_pipeline_names_and_labels_cannot_name_a_path(tmp_path, where, value):
    pipe = tmp_path / "p.toml"
    name, label = ("x", value) if where == "label" else (value, "ok")
    pipe.write_text(f'name = "{name}"\n[simulate]\nseed = 1\n[[simulate.runs]]\npath = "triangle"\n'
                    f'feed_mm_s = 150.0\n[registration]\nmode = "self"\n[[estimators]]\nname = "rpd"\n'
                    f'label = "{label}"\n')
    res = invoke("campaign", pipe, "--root", tmp_path / "root")
    assert res.exit_code == 2 and f"key '{'estimators[1].label' if where == 'label' else 'name'}'" in res.stderr
    assert listing(tmp_path) == ["p.toml"]


@pytest.mark.parametrize("key, value", [("imu.device_id", '"../../../x"'), ("imu.device_id", '"/etc/x"')])
def test_simulated_file_names_cannot_name_a_path(tmp_path, key, value):
    res = invoke("simulate", "--path", "triangle", "--feed", "150", "--out", tmp_path / "out", "--set",
                 f"{key}={value}")
    assert res.exit_code == 2 and "8 hexadecimal digits" in res.stderr, res.output
    assert listing(tmp_path) == []


def test_a_simulated_path_name_cannot_name_a_path(tmp_path):
    res = invoke("simulate", "--path", "../../triangle", "--feed", "150", "--out", tmp_path / "out")
    assert res.exit_code == 2 and "unknown path '../../triangle'" in res.stderr, res.output
    assert listing(tmp_path) == []


def test_a_pipeline_cannot_make_the_campaign_write_outside_its_root(golden_campaign, tmp_path):
    elsewhere = copy_run(golden_campaign, tmp_path / "elsewhere" / SCORED_RUN)
    pipe = tmp_path / "p.toml"
    pipe.write_text(f'name = "outside"\nrobot = "ur5e"\n[runs]\nfolders = ["elsewhere/{SCORED_RUN}"]\n'
                    '[registration]\nmode = "self"\n[report]\nruns = false\ncampaign = false\n'
                    '[[estimators]]\nname = "rpd"\n')
    before = listing(elsewhere)
    res = invoke("campaign", pipe, "--root", tmp_path / "root")
    assert res.exit_code in (0, 2), res.output
    assert listing(elsewhere) == before
    # the decision (docs/campaign.md): the run is copied into the root and processed there
    copy = tmp_path / "root" / SCORED_RUN
    assert res.exit_code == 0 and (copy / "evaluation" / "metrics.json").is_file()
    assert f"run '{SCORED_RUN}' lies outside --root" in res.stderr
    summary = json.loads((tmp_path / "root" / "campaign-summary.json").read_text())
    assert summary["runs"][SCORED_RUN]["source"] == str(elsewhere.resolve())


# --------------------------------------------------------------------------- no pickle, no eval

# Calls and imports that would run code or rebuild objects from bytes: none may take input data.
FORBIDDEN_MODULES = {"pickle", "cPickle", "dill", "cloudpickle", "marshal", "shelve", "joblib", "yaml"}
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__", "execfile", "input"}
FORBIDDEN_ATTRS = {("np", "load"), ("numpy", "load"), ("torch", "load"), ("pd", "read_pickle"),
                   ("os", "system"), ("os", "popen")}


def _python_files() -> list[Path]:
    return sorted(p for root in (REPO / "fusionctl", REPO / "plugins") for p in root.rglob("*.py"))


def test_no_pickle_eval_or_exec_in_the_package():
    """An AST scan of fusionctl/ and plugins/: precise (comments and strings do not count)."""
    found = []
    for path in _python_files():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        rel = path.relative_to(REPO)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [f"{rel}:{node.lineno} import {a.name}" for a in node.names
                          if a.name.split(".")[0] in FORBIDDEN_MODULES]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in FORBIDDEN_MODULES:
                found.append(f"{rel}:{node.lineno} from {node.module} import ...")
            elif isinstance(node, ast.Call):
                f = node.func
                if isinstance(f, ast.Name) and f.id in FORBIDDEN_CALLS:
                    found.append(f"{rel}:{node.lineno} {f.id}()")
                elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and \
                        (f.value.id, f.attr) in FORBIDDEN_ATTRS:
                    found.append(f"{rel}:{node.lineno} {f.value.id}.{f.attr}()")
                elif any(k.arg == "shell" and isinstance(k.value, ast.Constant) and k.value.value for k in node.keywords):
                    found.append(f"{rel}:{node.lineno} shell=True")
    assert found == []
    assert len(_python_files()) > 50             # the scan saw the package


def test_the_scan_would_catch_a_violation(tmp_path):
    """The AST scan above is not blind: the same rules flag each forbidden form."""
    src = textwrap.dedent("""
        import pickle
        from yaml import load
        x = eval(text)
        np.load(f, allow_pickle=True)
        subprocess.run(cmd, shell=True)
        # eval(text) in a comment and "pickle" in a string are fine
    """)
    tree = ast.parse(src)
    hits = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Import) and node.names[0].name in FORBIDDEN_MODULES:
            hits += 1
        elif isinstance(node, ast.ImportFrom) and node.module in FORBIDDEN_MODULES:
            hits += 1
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FORBIDDEN_CALLS:
            hits += 1
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                isinstance(node.func.value, ast.Name) and (node.func.value.id, node.func.attr) in FORBIDDEN_ATTRS:
            hits += 1
        elif isinstance(node, ast.Call) and any(k.arg == "shell" for k in node.keywords):
            hits += 1
    assert hits == 5


def test_a_bag_whose_type_name_carries_code_is_refused_and_the_code_never_runs(tmp_path):
    """rosbags compiles Python from a bag's message definitions: a crafted type name must not run."""
    from mcap.writer import Writer

    marker = tmp_path / "INJECTED"
    name = f"sensor_msgs/msg/JointState'\nimport os\nos.system('touch {marker}')\n#"
    bag = tmp_path / "crafted.mcap"
    with open(bag, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(name=name, encoding="ros2msg", data=b"float64 x\n")
        cid = w.register_channel(topic="/joint_states", message_encoding="cdr", schema_id=sid)
        w.add_message(channel_id=cid, log_time=1, publish_time=1, data=b"\x00\x01\x00\x00" + b"\x00" * 8)
        w.finish()
    from fusionctl.io import detect

    with pytest.raises(DataError, match="not a readable ROS 2 bag"):
        detect.read(bag, "robot", "rosbag")
    assert not marker.exists()


def test_bag_metadata_yaml_is_loaded_safely(tmp_path):
    """A metadata.yaml with a Python object tag is refused, not instantiated."""
    from tests.support.bags import write_bag

    from fusionctl.io import detect

    marker = tmp_path / "INJECTED"
    bag = write_bag(tmp_path / "bag")
    (bag / "metadata.yaml").write_text(f"rosbag2_bagfile_information: !!python/object/apply:os.system "
                                       f"['touch {marker}']\n")
    with pytest.raises(DataError, match="not a readable ROS 2 bag"):
        detect.read(bag, "robot", "rosbag")
    assert not marker.exists()


def test_config_values_are_data_not_code(ingested, tmp_path):
    marker = tmp_path / "INJECTED"
    res = invoke("run", ingested, "-e", "fk", "--set", f"rate_lowpass_hz=__import__('os').system('touch {marker}')")
    assert res.exit_code == 2 and "expected a number" in res.stderr
    assert not marker.exists()


# --------------------------------------------------------------------------- plugins contained

def test_a_plugin_that_exits_is_contained_and_named(ingested, plugins):
    """sys.exit() inside run(): the other estimator is written, the command fails (exit 1) naming it."""
    res = invoke("run", ingested, "-e", "exits", "-e", "rpd", "--label", "exits", "--label", "rpd-after-exit")
    assert res.exit_code == 1, res.output
    assert "estimator 'exits': failed on run 'run': SystemExit: 0" in res.stderr
    assert (ingested / "estimates" / "rpd-after-exit.parquet").is_file()
    assert not (ingested / "estimates" / "exits.parquet").exists()


def test_a_plugin_that_raises_is_contained_and_named(ingested, plugins):
    res = invoke("run", ingested, "-e", "boom", "-e", "rpd", "--label", "boom", "--label", "rpd-after-boom")
    assert res.exit_code == 1, res.output
    assert "estimator 'boom': failed on run 'run': RuntimeError: the model diverged" in res.stderr
    assert (ingested / "estimates" / "rpd-after-boom.parquet").is_file()


@pytest.fixture(scope="module")
def contained_campaign(golden_campaign, tmp_path_factory, plugins):
    """`fusionctl campaign` over the golden triangle with rpd, a raising, a crashing and fk.

    One worker (--jobs 1): with several, the death of one worker process also fails the
    stages running in the others at that moment (concurrent.futures breaks the whole pool),
    so which other stages fail would depend on timing.
    """
    root = tmp_path_factory.mktemp("contained") / "root"
    copy_run(golden_campaign, root / SCORED_RUN)
    pipe = root / "pipeline.toml"
    pipe.write_text(f'name = "contained"\nrobot = "ur5e"\n[runs]\nfolders = ["{SCORED_RUN}"]\n'
                    '[registration]\nmode = "self"\n[report]\nruns = false\ncampaign = true\n'
                    + "".join(f'[[estimators]]\nname = "{n}"\n' for n in ("rpd", "boom", "crash", "fk")))
    res = invoke("campaign", pipe, "--root", root, "--jobs", "1")
    return root, res


def test_campaign_contains_raising_and_crashing_plugins(contained_campaign):
    """A plugin that raises fails its stage only, one that kills its worker process is reported
    as such; the other estimators are scored; the command exits 1 naming both."""
    root, res = contained_campaign
    assert res.exit_code == 1, res.output
    assert "estimator 'boom': failed on run 'triangle_f150_r01': RuntimeError: the model diverged" in res.stderr
    assert "estimate-crash" in res.stderr and "died" in res.stderr
    summary = json.loads((root / "campaign-summary.json").read_text())
    assert {f["stage"] for f in summary["failed"]} == {"estimate-boom", "estimate-crash"}
    assert summary["runs"][SCORED_RUN]["status"] == "partial"
    metrics = json.loads((root / SCORED_RUN / "evaluation" / "metrics.json").read_text())
    assert sorted(metrics["estimators"]) == ["fk", "rpd"]
    assert sorted(p.name for p in (root / SCORED_RUN / "estimates").glob("*.parquet")) == ["fk.parquet",
                                                                                         "rpd.parquet"]
    _check_inert((root / "report" / "index.html").read_text(encoding="utf-8"))


def test_campaign_report_lists_failed_plugins_escaped(contained_campaign):
    root, _ = contained_campaign
    html = (root / "report" / "index.html").read_text(encoding="utf-8")
    assert "the model diverged &lt;script&gt;alert(1)&lt;/script&gt;" in html and "estimate-crash" in html
    rows = re.findall(r'<tr data-stage="([^"]*)" data-run="([^"]*)"><td>[^<]*</td><td>[^<]*</td><td>([^<]*)</td>',
                      html)
    assert sorted((stage, run) for stage, run, _ in rows) == [("estimate-boom", SCORED_RUN),
                                                              ("estimate-crash", SCORED_RUN)]
    assert any("died" in msg for stage, _, msg in rows if stage == "estimate-crash")
    # the run is shown as it is: scored (in the tables), but partial
    assert re.search(rf'<tr data-run="{SCORED_RUN}">.*?<td class="status-partial">partial</td>', html, re.S)
    assert "1 partial" in html and re.search(r'<tr data-group="[^"]*" data-estimator="fk">', html)


# --------------------------------------------------------------------------- plugins that hang

def test_a_plugin_that_hangs_fails_after_its_timeout_and_the_others_run(ingested, plugins):
    """A run() that never returns blocked `fusionctl run` forever; with --timeout 2 it fails
    (exit 1, naming it) and the estimator after it is written."""
    res = invoke("run", ingested, "-e", "sleeps", "-e", "rpd", "--label", "sleeps", "--label", "rpd-after-hang",
                 "--timeout", "2")
    assert res.exit_code == 1, res.output
    assert ("estimator 'sleeps': did not finish on run 'run' within its timeout of 2 s; it was abandoned "
            "(raise the limit with --timeout") in res.stderr
    assert (ingested / "estimates" / "rpd-after-hang.parquet").is_file()
    assert not (ingested / "estimates" / "sleeps.parquet").exists()


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_a_timeout_must_be_a_positive_number_of_seconds(ingested, value):
    res = invoke("run", ingested, "-e", "rpd", "--timeout", value)
    assert res.exit_code == 2 and "a timeout is a positive number of seconds" in res.stderr, res.output


@pytest.mark.slow
def test_a_campaign_records_a_hanging_plugin_as_failed_and_goes_on(golden_campaign, tmp_path, plugins):
    """`timeout_s` of [[estimators]]: the hanging estimator fails, the other is scored, the
    campaign ends (exit 1) with the run partial."""
    root = tmp_path / "root"
    copy_run(golden_campaign, root / SCORED_RUN)
    pipe = tmp_path / "pipeline.toml"
    pipe.write_text(f'name = "hangs"\nrobot = "ur5e"\n[runs]\nfolders = ["root/{SCORED_RUN}"]\n'
                    '[registration]\nmode = "self"\n[report]\nruns = false\ncampaign = false\n'
                    '[[estimators]]\nname = "sleeps"\ntimeout_s = 2\n[[estimators]]\nname = "rpd"\n')
    res = invoke("campaign", pipe, "--root", root, "--jobs", "1")
    assert res.exit_code == 1, res.output
    summary = json.loads((root / "campaign-summary.json").read_text())
    assert [(f["stage"], f["error"].split(": did not finish")[0]) for f in summary["failed"]] == [
        ("estimate-sleeps", "estimator 'sleeps'")]
    assert "within its timeout of 2 s" in summary["failed"][0]["error"]
    assert summary["runs"][SCORED_RUN]["status"] == "partial"
    metrics = json.loads((root / SCORED_RUN / "evaluation" / "metrics.json").read_text())
    assert sorted(metrics["estimators"]) == ["rpd"]


def test_a_pipeline_timeout_must_be_a_positive_number(tmp_path):
    pipe = tmp_path / "p.toml"
    pipe.write_text('name = "x"\n[simulate]\nseed = 1\n[[simulate.runs]]\npath = "triangle"\nfeed_mm_s = 150.0\n'
                    '[registration]\nmode = "self"\n[[estimators]]\nname = "rpd"\ntimeout_s = -3\n')
    res = invoke("campaign", pipe, "--root", tmp_path / "root")
    assert res.exit_code == 2 and "key 'estimators[1].timeout_s'" in res.stderr, res.output
    assert "a timeout is a positive number of seconds, got -3" in res.stderr


@pytest.mark.slow
def test_a_plugin_that_holds_the_gil_is_ended_by_the_hard_limit(ingested, plugins):
    """Native code that never releases the GIL starves the waiting thread too: 30 s (the
    grace, HARD_LIMIT_GRACE_S) after the timeout, faulthandler ends the process (exit 1)."""
    import subprocess

    from fusionctl.stages.estimate import HARD_LIMIT_GRACE_S

    proc = subprocess.run([sys.executable, "-c", "from fusionctl.cli import main; main()", "run", str(ingested),
                           "-e", "holds-gil", "--timeout", "1"], capture_output=True, text=True,
                          timeout=HARD_LIMIT_GRACE_S + 120)
    assert proc.returncode == 1, proc.stderr
    limit = int(1 + HARD_LIMIT_GRACE_S)
    assert f"Timeout (0:00:{limit:02d})!" in proc.stderr and proc.stdout == ""     # faulthandler's line
    assert not (ingested / "estimates" / "holds-gil.parquet").exists()
