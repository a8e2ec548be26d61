"""The HTML report and the run comparison, on a small real run; and the pages in headless Chromium."""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, dsmc

from pipeline.errors import InputError
from pipeline.report import build_report, compare_runs, format_comparison

ODD = "a&b<i>"  # a capture named from a file stem with HTML's special characters
CAPTURES = {"pyomeca_markers", "cmu_12_01_walk", "broken", ODD}


# ------------------------------------------------------------------------------------------ a run


def _png(path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(3, 2), dpi=50)
    t = np.linspace(0, 6, 50)
    ax.plot(t, np.sin(t))
    ax.set_title(title)
    fig.savefig(path)
    plt.close(fig)


def _webm(path: Path) -> None:
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP90"), 10, (64, 48))
    assert w.isOpened(), "OpenCV cannot write VP9 WebM here"
    for i in range(10):
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[:, :, 1] = 20 * i
        frame[10:30, 5 * i:5 * i + 10] = 255
        w.write(frame)
    w.release()
    assert path.stat().st_size > 0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A real `dsmc run` of two short captures, a broken file and an oddly named copy, with a plot
    and a tiny video added to one capture."""
    tmp = tmp_path_factory.mktemp("report")
    inputs = tmp / "in"
    inputs.mkdir()
    (inputs / "broken.bvh").write_text("HIERARCHY\nROOT x\n{")
    shutil.copy(SAMPLES / "pyomeca_markers.trc", inputs / f"{ODD}.trc")
    out = tmp / "run"
    extra = []
    from pipeline.config import SECTIONS

    if "video" in SECTIONS:  # rendering videos is another module's test; keep this one quick
        extra = ["--set", "video.enabled=false"]
    proc = dsmc("run", str(SAMPLES / "pyomeca_markers.trc"), str(SAMPLES / "cmu_12_01_walk.bvh"),
                str(inputs / "broken.bvh"), str(inputs / f"{ODD}.trc"), "--out", str(out), "--models",
                str(tmp / "models"), "--set", "learn.samples=1500", "--set", "run.max_duration_s=2", *extra,
                "--set", "export.enabled=true", "--no-progress")
    assert proc.returncode == 3, proc.stdout + proc.stderr  # one bad input
    walk = out / "cmu_12_01_walk"
    for name in ("path3d.png", "error.png"):
        if not (walk / "plots" / name).exists():
            _png(walk / "plots" / name, name)
    _png(walk / "plots" / "zz_custom.png", "custom")
    _png(walk / "plots" / "thumbnail.png", "thumb")
    _webm(walk / "video.webm")
    build_report(out)
    return out


@pytest.fixture
def run_copy(run_dir, tmp_path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(run_dir, dst)
    return dst


# ----------------------------------------------------------------------------------- HTML helpers


class _Page(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def _parse(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def _links(page: _Page) -> list[str]:
    return [v for _, attrs in page.tags for k, v in attrs.items() if k in ("href", "src") and v]


def _assert_links_resolve(html: Path) -> None:
    """Every href/src is relative, has no scheme or host, and names an existing file."""
    page = _parse(html)
    links = _links(page)
    assert links, html
    for link in links:
        if link.startswith("#"):
            continue
        u = urlsplit(link)
        assert not u.scheme and not u.netloc and not link.startswith("/"), (html, link)
        target = (html.parent / unquote(u.path)).resolve()
        assert target.is_file(), (html, link, target)
    raw = html.read_text(encoding="utf-8")
    assert "http://" not in raw and "https://" not in raw, html  # self-contained: nothing from the network
    assert not any(t == "script" and a.get("src") for t, a in page.tags)
    assert not any(t == "link" and a.get("rel") == "stylesheet" for t, a in page.tags)


def _rows(page: _Page) -> list[dict[str, str | None]]:
    return [a for t, a in page.tags if t == "tr" and "data-capture" in a]


# ---------------------------------------------------------------------------------------- report


def test_report_index_lists_every_capture(run_dir):
    report = run_dir / "report.html"
    assert report.is_file()
    page = _parse(report)
    rows = _rows(page)
    assert {r["data-capture"] for r in rows} == CAPTURES
    assert {r["data-capture"]: r["data-status"] for r in rows}["broken"] == "failed"
    assert sum(1 for t, a in page.tags if t == "table" and "sortable" in (a.get("class") or "")) == 1
    heads = [a for t, a in page.tags if t == "th" and "data-sort-col" in a]
    assert len({a["data-sort-col"] for a in heads}) == len(heads) >= 5 + 2 * 2 * 4
    metrics = {a.get("data-metric") for a in heads} - {None}
    for method in ("dsmc", "jacobian"):
        for arm in ("left", "right"):
            for key in ("rmse_lag_rel", "rmse_lag_m", "lag_s", "targets_reached"):
                assert f"{method}.{arm}.{key}" in metrics
            for key in ("swivel_deg_median", "hand_orientation_deg_median"):
                assert f"{method}.{arm}.{key}" in metrics
        for key in ("mpjpe_mm", "torso_deg_median", "head_deg_median", "penetration_max_mm"):
            assert f"{method}.body.{key}" in metrics
    text = " ".join(page.text)
    run = json.loads((run_dir / "run.json").read_text())
    assert run["config_sha256"][:12] in text and run["code_version"] in text
    assert "HIERARCHY is truncated" in text  # the failure's error
    m = json.loads((run_dir / "cmu_12_01_walk" / "metrics.json").read_text())
    r = m["results"]["dsmc"]["left"]
    assert f"{100 * r['rmse_lag_rel']:.2f}" in text and f"{1000 * r['rmse_lag_m']:.1f}" in text
    assert f"{r['targets_reached']}/{r['targets']}" in text
    imgs = [a["src"] for t, a in page.tags if t == "img"]
    assert "cmu_12_01_walk/plots/thumbnail.png" in imgs and all(i.endswith("/plots/thumbnail.png") for i in imgs)
    _assert_links_resolve(report)


def test_capture_pages(run_dir):
    for name in CAPTURES:
        _assert_links_resolve(run_dir / name / "index.html")
    walk = _parse(run_dir / "cmu_12_01_walk" / "index.html")
    imgs = [a["src"] for t, a in walk.tags if t == "img"]
    pngs = {p.name for p in (run_dir / "cmu_12_01_walk" / "plots").glob("*.png")} - {"thumbnail.png"}
    fixed = [n for n in ("path3d.png", "projections.png", "speed.png", "error.png", "torques.png") if n in pngs]
    assert imgs == [f"plots/{n}" for n in fixed + sorted(pngs - set(fixed))]  # every plot, in its order
    assert imgs[0] == "plots/path3d.png" and imgs[-1] == "plots/zz_custom.png"
    captions = [a.get("alt") for t, a in walk.tags if t == "img"]
    assert all(captions) and captions[-1] == "zz custom"
    video = [a for t, a in walk.tags if t == "video"]
    assert len(video) == 1 and {"controls", "muted", "playsinline"} <= set(video[0])
    assert video[0]["preload"] == "metadata"
    assert [(a["src"], a["type"]) for t, a in walk.tags if t == "source"][0] == ("video.webm", "video/webm")
    rows = {a["data-metric"] for t, a in walk.tags if t == "tr" and "data-metric" in a}
    assert {"rmse_m", "rmse_lag_m", "rmse_lag_rel", "lag_s", "targets", "targets_reached"} <= rows
    for key in ("swivel_deg_median", "hand_orientation_deg_median", "landmark_error_mm.elbow"):
        assert key in rows  # shown, as "—" where the capture lacks the channel
    body_rows = {a["data-body-metric"] for t, a in walk.tags if t == "tr" and "data-body-metric" in a}
    assert {"mpjpe_mm", "torso_deg_median", "head_deg_median", "penetration_frames_frac",
            "penetration_max_mm"} <= body_rows
    text = " ".join(walk.text)
    assert "dsmc − jacobian" in text and "retarget · left" in text and "simulation · dsmc" in text
    m = json.loads((run_dir / "cmu_12_01_walk" / "metrics.json").read_text())
    if m["results"]["dsmc"]["body"]["mpjpe_mm"] is None:
        assert "—" in text
    assert "no video" in " ".join(_parse(run_dir / "pyomeca_markers" / "index.html").text)
    # The exported motion, linked (and every link resolves, above): a BVH, two tables and a sidecar per method.
    exported = {a["href"] for t, a in walk.tags if t == "a" and a.get("href", "").startswith("export/")}
    assert exported == {f"export/{m}{ext}" for m in ("dsmc", "jacobian")
                        for ext in (".bvh", "_angles.csv", ".mot", ".json")}

    broken = _parse(run_dir / "broken" / "index.html")
    text = " ".join(broken.text)
    assert "failed" in text and "HIERARCHY is truncated" in text and "broken.bvh" in text


def test_names_are_escaped(run_dir):
    raw = (run_dir / "report.html").read_text(encoding="utf-8")
    assert "<i>" not in raw and "a&amp;b&lt;i&gt;" in raw
    page = _parse(run_dir / "report.html")
    assert not any(t == "i" for t, _ in page.tags)
    assert "a%26b%3Ci%3E/index.html" in _links(page)
    own = run_dir / ODD / "index.html"
    raw = own.read_text(encoding="utf-8")
    assert "<i>" not in raw and "a&amp;b&lt;i&gt;" in raw
    page = _parse(own)
    assert not any(t == "i" for t, _ in page.tags) and ODD in " ".join(page.text)


def test_report_without_run_json(run_copy):
    (run_copy / "run.json").unlink()
    for p in run_copy.glob("**/*.html"):
        p.unlink()
    report = build_report(run_copy)
    assert report == run_copy / "report.html"
    assert {r["data-capture"] for r in _rows(_parse(report))} == CAPTURES
    for name in CAPTURES:
        assert (run_copy / name / "index.html").is_file()
    _assert_links_resolve(report)


def test_metric_values_for_people():
    from pipeline.report import fmt_value

    assert fmt_value("mpjpe_mm", 12.34) == "12.3 mm"  # already mm: not scaled
    assert fmt_value("rmse_m", 0.01234) == "12.3 mm"
    assert fmt_value("landmark_error_mm.elbow", 20.0) == "20.0 mm"
    assert fmt_value("swivel_deg_median", 3.21) == "3.2°" and fmt_value("head_deg_median", 3.21, unit=False) == "3.2"
    assert fmt_value("penetration_frames_frac", 0.25) == "25.00 %"
    assert fmt_value("torso_deg_median", None) == "—"


def test_report_input_errors(tmp_path):
    with pytest.raises(InputError):
        build_report(tmp_path / "missing")
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(InputError, match="no capture results"):
        build_report(tmp_path / "empty")
    with pytest.raises(InputError):
        compare_runs(tmp_path / "missing", tmp_path / "empty")


# ------------------------------------------------------------------------------------- comparison


def test_compare_runs(run_dir, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(run_dir, b)
    walk = json.loads((b / "cmu_12_01_walk" / "metrics.json").read_text())
    a_walk = copy.deepcopy(walk)
    walk["results"]["dsmc"]["right"]["rmse_lag_m"] += 0.01
    walk["results"]["jacobian"]["left"]["targets_reached"] -= 1
    walk["results"]["jacobian"]["left"]["lag_s"] = None  # NaN in that run
    (b / "cmu_12_01_walk" / "metrics.json").write_text(json.dumps(walk))
    pm = json.loads((b / "pyomeca_markers" / "metrics.json").read_text())
    pm.update(status="failed", error="simulation diverged")
    (b / "pyomeca_markers" / "metrics.json").write_text(json.dumps(pm))
    shutil.rmtree(b / ODD)  # only in A
    run = json.loads((b / "run.json").read_text())
    run["captures"] = [c for c in run["captures"] if c["capture"] != ODD]
    (b / "run.json").write_text(json.dumps(run))
    shutil.copytree(run_dir / "pyomeca_markers", b / "extra")  # only in B (not in its run.json)

    cmp = compare_runs(run_dir, b)
    json.dumps(cmp, allow_nan=False)  # JSON-ready
    assert cmp["a"] == str(run_dir) and cmp["b"] == str(b)
    assert cmp["only_a"] == [ODD] and cmp["only_b"] == ["extra"]
    assert set(cmp["captures"]) == {"pyomeca_markers", "cmu_12_01_walk", "broken"}
    c = cmp["captures"]["cmu_12_01_walk"]
    assert c["status"] == ["ok", "ok"]
    d = c["results"]["dsmc"]["right"]["rmse_lag_m"]
    assert d["a"] == a_walk["results"]["dsmc"]["right"]["rmse_lag_m"]
    assert d["diff"] == pytest.approx(0.01, abs=1e-12) and d["b"] == pytest.approx(d["a"] + 0.01)
    assert c["results"]["jacobian"]["left"]["targets_reached"]["diff"] == -1
    assert c["results"]["jacobian"]["left"]["lag_s"] == {"a": a_walk["results"]["jacobian"]["left"]["lag_s"],
                                                         "b": None, "diff": None}
    for method, arms in c["results"].items():
        for arm, vals in arms.items():
            assert {"rmse_m", "rmse_lag_rel", "targets_reached_frac"} <= set(vals)
            for key, v in vals.items():
                if (method, arm, key) not in {("dsmc", "right", "rmse_lag_m"), ("jacobian", "left", "targets_reached"),
                                              ("jacobian", "left", "lag_s")}:
                    assert v["diff"] == 0, (method, arm, key)
    assert cmp["captures"]["pyomeca_markers"]["status"] == ["ok", "failed"]
    assert cmp["captures"]["broken"]["status"] == ["failed", "failed"]
    assert cmp["captures"]["broken"]["results"] == {}
    assert cmp["captures"]["broken"]["body"] == {}
    for method, vals in c["body"].items():  # the whole body's, where it has a number
        assert all(v["diff"] == 0 for v in vals.values()), method

    html = b / "compare.html"
    assert html.is_file()
    page = _parse(html)
    assert {r["data-capture"] for r in _rows(page)} == {"pyomeca_markers", "cmu_12_01_walk", "broken"}
    assert any(t == "table" and "sortable" in (a.get("class") or "") for t, a in page.tags)
    text = " ".join(page.text)
    assert "+10.0" in text and ODD in text and "extra" in text
    _assert_links_resolve(html)
    assert "<i>" not in html.read_text(encoding="utf-8")

    out = tmp_path / "elsewhere" / "cmp.html"
    compare_runs(run_dir, b, out)
    assert out.is_file()
    _assert_links_resolve(out)

    txt = format_comparison(cmp)
    line = next(ln for ln in txt.splitlines() if ln.startswith("cmu_12_01_walk") and " dsmc " in ln and "right" in ln)
    assert "(+10.0)" in line and "->" in line
    assert "status changed: pyomeca_markers: ok -> failed (simulation diverged)" in txt
    assert f"only in A: {ODD}" in txt and "only in B: extra" in txt


# ---------------------------------------------------------------------------------- the browser


def _chromium() -> str | None:
    """The headless browser, where one is installed (`.ci/run` installs Debian's `chromium`; tests never install)."""
    names = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
    return next((shutil.which(n) for n in names if shutil.which(n)), None)


def _browse(exe: str, profile: Path, url: str, *flags: str) -> subprocess.CompletedProcess:
    cmd = [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--no-default-browser-check", "--mute-audio", f"--user-data-dir={profile}",
           *flags, url]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the browser and its helpers, which we started
        out, err = proc.communicate()
        pytest.fail(f"chromium timed out on {url}: {err[-2000:]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def _body(dom: str) -> dict[str, str | None]:
    page = _Page()
    page.feed(dom)
    return next(a for t, a in page.tags if t == "body")


def test_pages_in_headless_chromium(run_dir, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("headless Chromium not found (Debian package `chromium`: `make browser` installs it, as .ci/run does)")
    profile = tmp_path / "profile"
    report = run_dir / "report.html"

    # the index: a screenshot that is not blank, and a DOM whose scripts ran without errors
    shot = tmp_path / "report.png"
    p = _browse(exe, profile, report.as_uri(), f"--screenshot={shot}", "--window-size=1280,900",
                "--hide-scrollbars", "--virtual-time-budget=3000")
    assert shot.is_file(), p.stderr[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (900, 1280)
    assert float(img.std()) > 10, "the screenshot is blank"
    assert (img.min(axis=2) < 100).mean() > 0.01  # some dark text on the page
    dom = _browse(exe, profile, report.as_uri(), "--dump-dom", "--virtual-time-budget=3000").stdout
    body = _body(dom)
    assert body.get("data-ready") == "1" and body.get("data-sortable") == "1", dom[:2000]
    assert not body.get("data-errors"), body.get("data-errors")

    # sorting by a click on a header: frames ascending (blanks last), then descending
    frames = {n: json.loads((run_dir / n / "metrics.json").read_text()).get("frames") for n in CAPTURES}
    probe = run_dir / "_sort_probe.html"
    probe.write_text(report.read_text(encoding="utf-8").replace("</body>", """<script>
document.addEventListener("DOMContentLoaded", function () {
  var th = Array.prototype.find.call(document.querySelectorAll("#captures th"),
                                     function (t) { return t.textContent.trim().indexOf("frames") === 0; });
  function order() { return Array.prototype.map.call(document.querySelectorAll("#captures tbody tr"),
                                                     function (r) { return r.getAttribute("data-capture"); }); }
  th.click(); var up = order(); th.click(); var down = order();
  document.body.setAttribute("data-up", JSON.stringify(up));
  document.body.setAttribute("data-down", JSON.stringify(down));
});
</script></body>"""), encoding="utf-8")
    try:
        body = _body(_browse(exe, profile, probe.as_uri(), "--dump-dom", "--virtual-time-budget=2000").stdout)
    finally:
        probe.unlink()
    known = sorted((n for n in CAPTURES if frames[n] is not None), key=lambda n: frames[n])
    up, down = json.loads(body["data-up"]), json.loads(body["data-down"])
    assert [frames[n] for n in up[:len(known)]] == [frames[n] for n in known] and up[-1] == "broken"
    assert [frames[n] for n in down[:len(known)]] == [frames[n] for n in known][::-1] and down[-1] == "broken"

    # at 1280x800 nothing of the index is cut: the page does not scroll sideways (the wide table scrolls in its
    # own box), and scrolled to its far right the table keeps the capture names in view
    probe.write_text(report.read_text(encoding="utf-8").replace("</body>", """<script>
document.addEventListener("DOMContentLoaded", function () { setTimeout(function () {
  var d = document.documentElement, wrap = document.querySelector(".table-wrap");
  var name = document.querySelector("#captures tbody td.name");
  var before = name.getBoundingClientRect().left;
  wrap.scrollLeft = wrap.scrollWidth;
  document.body.setAttribute("data-fit", JSON.stringify({page: d.scrollWidth, view: d.clientWidth,
    table: wrap.scrollWidth, box: wrap.clientWidth, scrolled: wrap.scrollLeft, before: before,
    after: name.getBoundingClientRect().left, wrapLeft: wrap.getBoundingClientRect().left}));
}, 50); });
</script></body>"""), encoding="utf-8")
    try:
        body = _body(_browse(exe, profile, probe.as_uri(), "--dump-dom", "--window-size=1280,800",
                             "--virtual-time-budget=2000").stdout)
    finally:
        probe.unlink()
    fit = json.loads(body["data-fit"])
    assert fit["page"] <= fit["view"], fit  # no sideways scrolling of the page
    assert fit["box"] <= fit["view"] and fit["table"] > fit["box"] and fit["scrolled"] > 0, fit  # the table scrolls in its box
    assert abs(fit["after"] - fit["before"]) < 2 and fit["after"] >= fit["wrapLeft"] - 1, fit  # the names stay in view

    # a capture page: the video loads, no errors; the failed capture's page shows its error
    page = run_dir / "cmu_12_01_walk" / "index.html"
    body = _body(_browse(exe, profile, page.as_uri(), "--dump-dom", "--virtual-time-budget=5000").stdout)
    assert body.get("data-video") == "loaded", body
    assert body.get("data-ready") == "1" and not body.get("data-errors"), body
    shot = tmp_path / "capture.png"
    _browse(exe, profile, page.as_uri(), f"--screenshot={shot}", "--window-size=1280,900", "--hide-scrollbars",
            "--virtual-time-budget=3000")
    assert float(cv2.imread(str(shot)).std()) > 10
    dom = _browse(exe, profile, (run_dir / "broken" / "index.html").as_uri(), "--dump-dom").stdout
    assert "HIERARCHY is truncated" in dom and not _body(dom).get("data-errors")
    dom = _browse(exe, profile, (run_dir / ODD / "index.html").as_uri(), "--dump-dom").stdout
    assert "a&amp;b&lt;i&gt;" in dom and "<i>" not in dom


_VIDEO_PROBE = """<script>
var out = {};
function note(id, v) {
  out[id] = {ready: v.readyState, duration: v.duration, error: v.error ? v.error.code : null,
             can: v.canPlayType(id === "mp4" ? 'video/mp4; codecs="avc1.640028"' : 'video/webm; codecs="vp9"')};
  document.body.setAttribute("data-probe", JSON.stringify(out));
}
document.addEventListener("DOMContentLoaded", function () {
  ["mp4", "webm"].forEach(function (id) {
    var v = document.createElement("video");
    v.muted = true; v.preload = "auto"; v.src = "video." + id;
    v.addEventListener("loadeddata", function () { note(id, v); });
    v.addEventListener("error", function () { note(id, v); });
    document.body.appendChild(v);
  });
});
</script></body>"""


def test_both_videos_play_in_headless_chromium(tmp_path):
    """A real capture's H.264 MP4 and VP9 WebM (PyAV), on its report page: the browser says it can play each,
    loads its frames (readyState >= 2) and finds it as long as the capture, within one frame."""
    exe = _chromium()
    if exe is None:
        pytest.skip("headless Chromium not found (Debian package `chromium`: `make browser` installs it, as .ci/run does)")
    out = tmp_path / "run"
    proc = dsmc("run", str(SAMPLES / "pyomeca_markers.trc"), "--out", str(out), "--models", str(tmp_path / "models"),
                "--set", "learn.samples=1500", "--set", "run.methods=[jacobian]", "--set", "video.method=jacobian",
                "--set", "video.formats=[webm, mp4]",
                "--no-progress")
    assert proc.returncode == 0, proc.stderr
    folder = out / "pyomeca_markers"
    m = json.loads((folder / "metrics.json").read_text())
    page = folder / "index.html"
    probe = folder / "_video_probe.html"
    probe.write_text(page.read_text(encoding="utf-8").replace("</body>", _VIDEO_PROBE), encoding="utf-8")
    body = _body(_browse(exe, tmp_path / "profile", probe.as_uri(), "--dump-dom", "--autoplay-policy=no-user-gesture-required",
                         "--virtual-time-budget=8000").stdout)
    got = json.loads(body.get("data-probe") or "{}")
    assert set(got) == {"mp4", "webm"}, got
    fps = 30.0  # video.fps's default
    for fmt, v in got.items():
        assert v["can"] in ("probably", "maybe") and v["error"] is None and v["ready"] >= 2, (fmt, v)
        assert abs(v["duration"] - m["duration_s"]) <= 1.0 / fps + 1e-6, (fmt, v["duration"], m["duration_s"])
