"""jaxquad.report: the files of a tiny run's report, self-contained and escaped HTML (checked in headless
Chromium when it is installed), the PDF's pages and text, and `jaxquad report`'s exit codes."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from report_checks import check_pdf_is_the_html
from typer.testing import CliRunner

from jaxquad.cli import app
from jaxquad.sweep.storage import manifest_bytes

# One worker runs this module, so its module fixture is built once.
pytestmark = pytest.mark.xdist_group("report")

EVIL = "<script>alert(1)</script>"
# 25 steps and a noisy sensor, as tests/test_sweep.py's study: the scenario's static shape, so the
# chunk programs (and the traces' programs) are the ones that module compiles, shared through the
# run's compilation cache (each MPC-family program is ~20 s of compile on 2 busy cores).
STUDY = f"""
name = "tiny-report"
description = "tiny {EVIL} & co"
precision = "float32"
[sampler]
method = "sobol"
samples = 16
seed = 3
[scenario]
reference = "tracking"
steps = 25
[controllers.pid]
type = "pid"
[controllers.do-afmpc]
type = "do-afmpc"
[uncertain.inertia_x]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
[uncertain.inertia_z]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
[uncertain.noise_angle_std]
dist = "uniform"
low = 0.0
high = 0.002
[readings]
enabled = true
samples = 8
names = ["horizon_update", "previous_input"]  # (tests/test_readings.py runs every reading)
[paper]
source = "Table 4"
[paper.tables.t4]
title = "Table 4 <b>as printed</b>"
columns = ["rmse_roll_rad", "rmse_yaw_rad"]
units = ["deg", "deg"]
pid = [0.0599, 0.0775]
do-afmpc = [0.0251, 0.0332]
[[paper.claims]]
text = "DO-AFMPC roll RMSE 58% below PID {EVIL}"
kind = "relative"
metric = "rmse_roll_rad"
controller = "do-afmpc"
baseline = "pid"
value = -0.58
"""


def _browser():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from jaxquad.report import build_report
    from jaxquad.sweep import run_sweep
    from jaxquad.sweep.reading_runs import run_readings

    root = tmp_path_factory.mktemp("report")
    study = root / "tiny.toml"
    study.write_text(STUDY)
    out = root / "run"
    # One device whatever an earlier test of this worker set up (the CLI asks for one per core).
    run_sweep(study, out=out, save_traces=2, devices=1, progress=False)
    run_readings(out, progress=False)
    return out, build_report(out)


def test_report_files_exist(run):
    out, paths = run
    assert paths["html"] == out / "report.html" and paths["pdf"] == out / "report.pdf"
    names = {p.name for k, p in paths.items() if k.startswith("figure:")}
    assert {
        "distributions.png",
        "paired.png",
        "sensitivity.png",
        "scatter.png",
        "convergence.png",
        "traces.png",
    } <= names
    for p in paths.values():
        assert p.is_file() and p.stat().st_size > 1000
        assert p.read_bytes()[:4] in (b"\x89PNG", b"%PDF", b"<!DO")
    assert not list(out.rglob("*.tmp"))


def test_html_is_self_contained_and_escaped(run):
    html = run[1]["html"].read_text()
    # Nothing fetched: no http(s) or protocol-relative src/href, every image a data URI.
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:|//)""", html, re.I)
    assert "<link" not in html and "@import" not in html and "url(" not in html
    imgs = re.findall(r"<img\b[^>]*>", html)
    assert len(imgs) >= 6
    assert all(re.search(r'src="data:image/png;base64,[A-Za-z0-9+/=]+"', i) for i in imgs)
    # Study-provided text is shown, escaped.
    assert EVIL not in html and "<b>as printed</b>" not in html
    assert "tiny &lt;script&gt;alert(1)&lt;/script&gt; &amp; co" in html
    assert "Table 4 &lt;b&gt;as printed&lt;/b&gt;" in html
    assert "<script" not in html
    # The sections a reader looks for.
    for text in (
        "Provenance",
        "Mean [95% CI] per controller",
        "Paired comparison against do-afmpc",
        "Sensitivity",
        "Convergence",
        "Time traces",
        "Failures",
        "The paper&#39;s claims",
        "Interpretation defaults",
    ):
        assert text in html, text
    assert re.search(r"(not reproduced|partly reproduced|reproduced)</td>", html)


def test_the_readings_section_is_computed_from_the_readings_runs(run):
    import pandas as pd

    from jaxquad.report.content import collect

    out, paths = run
    assert "Which readings move the result" in paths["html"].read_text()
    section = next(s for s in collect(out).sections if s.id == "readings")
    changes = next(
        b for b in section.blocks if getattr(b, "title", "").startswith("Change under each reading")
    )
    rows = {(r[0], r[2]): r for r in changes.rows}
    assert ("horizon_update", "do-afmpc") in rows and ("horizon_update", "pid") not in rows  # PID has no Np
    # The roll RMSE change under the other horizon update order, computed here from the two run folders.
    base = pd.read_parquet(out / "results.parquet")
    base = base[(base.controller == "do-afmpc") & (base["sample"] < 8)]
    late = pd.read_parquet(out / "readings" / "horizon_update" / "results.parquet")
    change = late["rmse_roll_rad"].mean() / base["rmse_roll_rad"].mean() - 1
    assert rows[("horizon_update", "do-afmpc")][4].startswith(f"{100 * change:+.1f}%")
    flips = next(
        b for b in section.blocks if getattr(b, "title", "") == "Claims whose verdict a reading changes"
    )
    assert flips.rows  # a row per flipped verdict, or one saying there is none


def test_provenance_says_where_the_chunks_ran(run, tmp_path):
    import socket

    from jaxquad.report.content import collect

    out, _ = run
    here = f"1 local cpu device(s) on {socket.gethostname()}"
    assert dict(collect(out).provenance)["computed on"] == f"{here}; blocks of 64 samples"
    # The same run as if its second session had come back from a cluster (the record it writes).
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    cluster = {
        "executor": "cluster",
        "scheduler": "tcp://10.0.0.1:8786",
        "workers": ["a", "b"],
        "hardware": ["x86_64 EPYC (cpu)"],
    }
    manifest["sessions"].append({**manifest["sessions"][0], **cluster})
    (copy / "manifest.json").write_bytes(manifest_bytes(manifest))  # as a sweep writes it
    assert dict(collect(copy).provenance)["computed on"] == (
        f"{here}; then dask cluster at tcp://10.0.0.1:8786, 2 worker(s) at the start; hardware: x86_64 EPYC "
        "(cpu); blocks of 64 samples"
    )
    # A folder written before sessions recorded it kept the last session's in settings_info.
    manifest["sessions"] = [{"start": "-", "end": "-", "wall_s": 1.0}]
    manifest["settings_info"] = {"devices": None, "device_kind": None, "cluster": cluster}
    (copy / "manifest.json").write_bytes(manifest_bytes(manifest))  # as a sweep writes it
    assert dict(collect(copy).provenance)["computed on"].startswith("dask cluster at tcp://10.0.0.1:8786")


def test_the_pdf_is_the_html_laid_out_for_print(run):
    check_pdf_is_the_html(run[0])


def test_without_weasyprint_the_html_is_written_and_the_pdf_removed(run, tmp_path, monkeypatch):
    import jaxquad.report.pdf as pdf
    from jaxquad.report import build_report

    copy = tmp_path / "run"
    shutil.copytree(run[0], copy)
    assert (copy / "report.pdf").is_file()
    monkeypatch.setattr(pdf, "_weasyprint", lambda: (None, "OSError: cannot load library 'libpango-1.0-0'"))
    with pytest.warns(RuntimeWarning, match="libpango-1.0-0 libpangoft2-1.0-0; report.html is complete"):
        paths = build_report(copy)
    assert "pdf" not in paths and not (copy / "report.pdf").exists()
    # Only the "report written" time differs (the run's "finished" time may be the same second as
    # it, so the replacement names the field).
    written = "<dt>report written</dt><dd>{}</dd>"
    assert paths["html"].read_text() == run[1]["html"].read_text().replace(
        str(run[0].resolve()), str(copy.resolve())
    ).replace(written.format(_written(run[1]["html"])), written.format(_written(paths["html"])))


def _written(path) -> str:
    return re.search(r"<dt>report written</dt><dd>([^<]*)</dd>", path.read_text()).group(1)


def test_the_report_opens_with_its_results_and_shows_no_markup_or_paths(run):
    import numpy as np
    import pandas as pd

    from jaxquad.report.content import collect

    out, paths = run
    html = paths["html"].read_text()
    order = [m.group(1) for m in re.finditer(r'<section id="([\w-]+)"', html)]
    assert order[0] == "results" and order[-2:] == ["appendix", "provenance"]
    # The headline's "vs do-afmpc" is the ratio of paired means, computed here from results.parquet.
    res = pd.read_parquet(out / "results.parquet")
    res["rmse_norm_rad"] = np.sqrt(sum(res[f"rmse_{a}_rad"] ** 2 for a in ("roll", "pitch", "yaw")))
    head = next(s for s in collect(out).sections if s.id == "results")
    rows = {r[0]: r for r in head.blocks[1].rows}
    wide = res.pivot(index="sample", columns="controller", values="rmse_norm_rad")
    ok = ~res.pivot(index="sample", columns="controller", values="diverged").astype(bool)
    both = ok["pid"] & ok["do-afmpc"] & np.isfinite(wide["pid"]) & np.isfinite(wide["do-afmpc"])
    change = wide.loc[both, "pid"].mean() / wide.loc[both, "do-afmpc"].mean() - 1
    assert rows["pid"][2].startswith(f"{100 * change:+.1f}% [")
    assert rows["do-afmpc"][2] == "(baseline)"
    # Beside the mean, the samples it is over: pid's valid ones, of 16, and the diverged.
    used, failed = int((ok["pid"] & np.isfinite(wide["pid"])).sum()), int((~ok["pid"]).sum())
    assert used == 16 - failed and rows["pid"][4] == f"{used} of 16 ({failed} diverged)"
    # No literal markdown, no file of the development tree.
    visible = re.sub(r"<(style|script)[^>]*>.*?</\1>", " ", html, flags=re.S)
    for literal in ("\\|", "**", "`", "docs/", "shared/", "README"):
        assert literal not in visible, literal


def test_a_spread_that_dwarfs_the_others_gets_one_axis_per_controller():
    import numpy as np
    import pandas as pd

    from jaxquad.report import figures as F

    rng = np.random.default_rng(0)
    n = 200
    wide = rng.lognormal(0, 1.0, n)  # PID-like long tail
    narrow = 1 + 0.01 * rng.standard_normal(n)  # an MPC, 1% spread
    res = pd.DataFrame(
        {
            "controller": ["a"] * n + ["b"] * n,
            "sample": list(range(n)) * 2,
            "diverged": False,
            "m_rad": np.r_[wide, narrow],
            "same_rad": np.r_[narrow, narrow + 0.01],
        }
    )
    fig = F.distributions(res, ["a", "b"], ["m_rad", "same_rad"])
    per_row = [len(sub.axes) for sub in fig.subfigs]
    assert per_row == [2, 1]  # m: own axis per controller; same: one shared axis
    assert "one axis per controller" in fig.subfigs[0]._suptitle.get_text()


def test_html_renders_in_headless_chromium(run, tmp_path):
    browser = _browser()
    if browser is None:
        if os.environ.get("JAXQUAD_REQUIRE_BROWSER") == "1":
            pytest.fail(
                "JAXQUAD_REQUIRE_BROWSER=1 but no chromium, chromium-browser or google-chrome on PATH"
            )
        pytest.skip("no chromium on PATH (set JAXQUAD_REQUIRE_BROWSER=1 to make this a failure)")
    html = run[1]["html"].read_text()
    # A probe, allowed by relaxing only the script part of the report's CSP: it records script errors,
    # console errors and CSP violations (any attempt to fetch something) and, once loaded, how many
    # images decoded, into attributes of <body> that --dump-dom prints.
    probe = """<script>
var errs = [];
window.addEventListener('error', function (e) { errs.push('error: ' + e.message); }, true);
document.addEventListener('securitypolicyviolation', function (e) { errs.push('csp: ' + e.blockedURI); });
var ce = console.error;
console.error = function () {
  errs.push('console: ' + [].join.call(arguments, ' '));
  ce.apply(console, arguments);
};
window.addEventListener('load', function () {
  var imgs = [].slice.call(document.images);
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  document.body.setAttribute('data-images', imgs.length);
  document.body.setAttribute('data-broken', bad.length);
  document.body.setAttribute('data-errors', errs.join(' | ') || 'none');
  document.body.setAttribute('data-width', document.documentElement.scrollWidth);
  document.body.setAttribute('data-viewport', window.innerWidth);
  var boxes = [].slice.call(document.querySelectorAll('.wrap'));
  var wide = boxes.filter(function (w) { return w.scrollWidth > w.clientWidth + 1; });
  document.body.setAttribute('data-tables', boxes.length);
  document.body.setAttribute('data-scrolling', wide.map(function (w) {
    var h = w.previousElementSibling; return (h ? h.textContent : '?') + ' ' + w.scrollWidth;
  }).join(' | ') || 'none');
});
</script>"""
    assert "script-src 'none'" in html
    probed = html.replace("script-src 'none'", "script-src 'unsafe-inline'").replace(
        "<title>", probe + "<title>", 1
    )
    page = tmp_path / "probe.html"
    page.write_text(probed)
    common = [
        browser,
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        "--allow-file-access-from-files",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--virtual-time-budget=10000",
    ]
    shots = {}
    for label, width in (("desktop", 1280), ("phone", 390)):
        # Headless Chromium lays a window out at least 500 px wide, so the page is shown in an iframe
        # of exactly the width under test; the frame copies the probe's findings out for --dump-dom.
        frame = tmp_path / f"frame-{label}.html"
        frame.write_text(f"""<!DOCTYPE html><html><body style="margin:0">
<iframe id="f" src="{page.name}" style="width:{width}px;height:2400px;border:0"></iframe>
<script>
(function poll() {{
  var b = document.getElementById('f').contentDocument.body;
  if (b && b.hasAttribute('data-images')) {{
    for (var a of b.attributes) if (a.name.startsWith('data-')) document.body.setAttribute(a.name, a.value);
  }} else setTimeout(poll, 50);
}})();
</script></body></html>""")
        size = f"{max(width, 500)},2400"
        dom = subprocess.run(
            [*common, f"--window-size={size}", "--dump-dom", frame.as_uri()],
            capture_output=True,
            text=True,
            timeout=120,
        )
        body = re.search(r"<body([^>]*)>", dom.stdout)
        assert body, dom.stderr[-2000:]
        attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', body.group(1)))
        assert attrs.get("errors") == "none", attrs
        assert int(attrs["images"]) >= 6 and attrs["broken"] == "0", attrs
        # The page itself never scrolls sideways (on a phone, wide tables scroll inside their own box);
        # in a 1280 px window no table has a hidden part to scroll to.
        assert int(attrs["viewport"]) == width and int(attrs["width"]) <= width, attrs
        assert int(attrs["tables"]) >= 10, attrs
        if label == "desktop":
            assert attrs["scrolling"] == "none", attrs
        shots[label] = tmp_path / f"report-{label}.png"
        subprocess.run(
            [*common, f"--window-size={size}", f"--screenshot={shots[label]}", frame.as_uri()],
            capture_output=True,
            timeout=120,
            check=True,
        )
        assert shots[label].read_bytes()[:4] == b"\x89PNG"
    keep = os.environ.get("JAXQUAD_SCREENSHOT_DIR")
    if keep:
        for p in shots.values():
            shutil.copy(p, keep)


def test_report_command(run, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["report", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "is not a folder" in res.output
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "manifest.json").write_text('{"status": "interrupted"}')
    res = runner.invoke(app, ["report", str(tmp_path / "half")])
    assert res.exit_code == 2 and "missing study.toml, results.parquet" in res.output
    for f in ("study.toml", "results.parquet"):
        shutil.copy(run[0] / f, tmp_path / "half" / f)
    res = runner.invoke(app, ["report", str(tmp_path / "half")])
    assert res.exit_code == 2 and "not finished" in res.output and "resume it" in res.output


# ---------------------------------------------------------------------------
# The helper process (jaxquad.report.worker).


def _helpers_of_this_process() -> list[int]:
    """PIDs of this process's children that run a report helper."""
    found = []
    for d in os.listdir("/proc"):
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes()
        except (OSError, ValueError):
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid() and b"jaxquad.report.worker" in cmd:
            found.append(int(d))
    return found


def test_a_report_written_with_a_helper_process_is_the_same(run, tmp_path, monkeypatch):
    from jaxquad.report import build_report, report_helper

    copy = tmp_path / "run"
    shutil.copytree(run[0], copy)
    for f in ("report.html", "report.pdf"):
        (copy / f).unlink()
    shutil.rmtree(copy / "figures")
    monkeypatch.setenv("JAXQUAD_REPORT_HELPER", "1")
    helper = report_helper()
    if helper is None:
        pytest.skip("one CPU: no helper")
    with helper:
        assert helper.call(os.getpid) != os.getpid()  # a process of its own, not the fallback
        paths = build_report(copy, helper=helper)
        # The sections, whether WeasyPrint is there, the PDF: each ran in the helper.
        assert (helper.served, helper.fallbacks) == (4, 0)
    assert not _helpers_of_this_process()
    written = "<dt>report written</dt><dd>{}</dd>"
    assert paths["html"].read_text() == run[1]["html"].read_text().replace(
        str(run[0].resolve()), str(copy.resolve())
    ).replace(written.format(_written(run[1]["html"])), written.format(_written(paths["html"])))
    figures = sorted(p.name for p in (run[0] / "figures").iterdir())
    assert figures == sorted(p.name for p in (copy / "figures").iterdir())
    for name in figures:
        assert (copy / "figures" / name).read_bytes() == (run[0] / "figures" / name).read_bytes(), name
    check_pdf_is_the_html(copy)
    assert not list(copy.rglob("*.tmp"))


def test_a_call_the_helper_cannot_run_runs_in_the_caller():
    from jaxquad.report.worker import Helper

    with Helper() as helper:
        assert helper.call(lambda: 7) == 7 and helper.fallbacks == 1  # not picklable: never sent
        # It fails there too: the caller sees the function's own exception, raised here.
        with pytest.raises(ValueError, match="invalid literal"):
            helper.call(int, "x")
        assert helper.fallbacks == 2
        assert helper.call(os.getpid) != os.getpid()  # still serving
        helper._process.kill()
        helper._process.wait()
        assert helper.call(os.getpid) == os.getpid() and helper.fallbacks == 3
        with pytest.raises(RuntimeError, match="nothing was submitted"):
            helper.result()


def test_the_helper_is_off_where_it_cannot_pay(monkeypatch):
    from jaxquad.report import report_helper, worker

    monkeypatch.setenv("JAXQUAD_REPORT_HELPER", "0")
    assert not worker.wanted() and report_helper() is None
    monkeypatch.setenv("JAXQUAD_REPORT_HELPER", "1")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert not worker.wanted()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert worker.wanted()


def test_a_sweep_with_a_bad_study_stops_its_helper(tmp_path, monkeypatch):
    import jaxquad.report

    monkeypatch.setenv("JAXQUAD_REPORT_HELPER", "1")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    made, start = [], jaxquad.report.report_helper
    monkeypatch.setattr(jaxquad.report, "report_helper", lambda: made.append(start()) or made[-1])
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[controllers.a]\ntype = "pid"\n[uncertain.inertia_x]\ndist = "uniform"\n'
        "low = 1.2\nhigh = 1.1\nrelative = true\n"
    )
    res = CliRunner().invoke(app, ["sweep", str(bad), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and "uncertain.inertia_x.low: must be <= high" in res.output, res.output
    assert not (tmp_path / "out").exists()
    # Started before the study was read, and stopped (killed, not waited for) on the way out.
    assert len(made) == 1 and made[0]._process.returncode is not None
    assert not _helpers_of_this_process()


def test_an_interrupted_wait_stops_the_helper():
    """Ctrl-C (a real SIGINT) while the caller waits for the helper: the wait stops at once and the
    helper is killed, not waited for (the call sleeps 30 s), so a PDF it was writing cannot land
    after the caller has cleaned up. In a process of its own, as the command line sets it up: an
    xdist worker ignores SIGINT, which a child it starts inherits."""
    import subprocess
    import sys

    code = """
import os, signal, sys, threading, time
from jaxquad import _stop
from jaxquad.report.worker import Helper
# A terminal's process with the command line's handler: a test worker may have SIGINT ignored, and a
# child inherits that.
signal.signal(signal.SIGINT, _stop.request)
with Helper() as helper:
    helper.submit(time.sleep, 30)
    t = time.monotonic()
    threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT)).start()
    try:
        helper.result()
    except KeyboardInterrupt:
        waited = time.monotonic() - t
        print(helper._process.returncode, round(waited, 1))
        sys.exit(0)
print("not interrupted")
sys.exit(1)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    returncode, waited = r.stdout.split()
    assert int(returncode) == -9 and float(waited) < 10
