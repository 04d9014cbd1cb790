"""Dataset defaults, fast previews, the contact sheet's cap and the batch report (report.html),
the report also rendered by a real headless browser (Debian's chromium: skipped without it
unless BEZIER_BATCH_REQUIRE_CHROMIUM=1 or BEZIER_BATCH_REQUIRE_BACKENDS=1;
BEZIER_BATCH_KEEP_SCREENSHOT=PATH keeps its screenshot to look at)."""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
from PIL import Image

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.io import manifest, preview, report
from bezier_batch.io.outputs import (
    CONTACT_SHEET_LIMIT,
    PREVIEW_GRID,
    OutputOptions,
    write_contact_sheet,
)

SMALL = ["--grid", "16", "--backend", "numpy", "-q"]


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bezier_batch.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def rows_of(directory) -> list[dict]:
    return [json.loads(line) for line in (directory / "manifest.jsonl").read_text().splitlines()]


def test_fit_writes_maps_and_the_manifest_by_default_and_quiet_is_quiet(tmp_path, real_face):
    np.save(tmp_path / "face.npy", real_face)
    np.save(tmp_path / "huge.npy", real_face * 1e300)  # overflows: warnings without --quiet
    out = tmp_path / "out"
    done = cli(
        "fit", str(tmp_path / "face.npy"), str(tmp_path / "huge.npy"), "-o", str(out), *SMALL
    )
    assert done.returncode == 0, done.stderr
    assert "Warning" not in done.stderr and "Traceback" not in done.stderr
    assert all(": FAILED: " in line for line in done.stderr.splitlines())  # no progress either
    names = {p.name for p in out.iterdir()}
    assert {"face.exr", "manifest.jsonl", "config.json", "report.html"} <= names
    suffixes = {p.suffix for p in out.iterdir() if p.name != ".bezier-batch.lock"}
    assert suffixes == {".exr", ".jsonl", ".json", ".html"}
    rows = {row["id"]: row for row in rows_of(out)}
    assert rows["face"]["files"] == ["face.exr"]
    config = json.loads((out / "config.json").read_text())
    assert config["outputs"]["outputs"] == ["exr"]
    assert config["started"] <= rows["face"]["t"]  # rows carry their finish time
    assert rows["face"]["t"] == pytest.approx(config["started"], abs=120)


def test_previews_are_on_request_and_carry_every_panel(tmp_path, real_face):
    np.save(tmp_path / "face.npy", real_face)
    out = tmp_path / "out"
    done = cli(
        "fit", str(tmp_path / "face.npy"), "-o", str(out), "--outputs", "exr,preview", *SMALL
    )
    assert done.returncode == 0, done.stderr
    assert rows_of(out)[0]["files"] == ["face.exr", "face.png"]
    with Image.open(out / "face.png") as png:
        assert png.format == "PNG" and png.size == (3 * preview.PANEL_PIXELS, preview.PANEL_PIXELS)
        pixels = np.asarray(png.convert("RGB")).astype(int)
    size = preview.PANEL_PIXELS
    landmarks, surface, depth = (pixels[:, k * size : (k + 1) * size] for k in range(3))
    for panel in (landmarks, surface, depth):
        assert panel.std() > 10  # drawn, not blank

    def share(panel, colour, tolerance=12):
        return (np.abs(panel - colour).max(axis=-1) <= tolerance).mean()

    assert share(surface, preview.BLUE) > 0.003  # net lines
    assert share(surface, preview.RED) > 0.001  # landmarks
    shaded = (np.ptp(surface, axis=-1) < 40) & (surface.mean(axis=-1) < 235)
    assert shaded.mean() > 0.2  # the grey-blue shaded surface fills the panel
    viridis = preview.colour_map("viridis", np.linspace(0, 1, 9)).astype(int)
    for colour in viridis[[0, 4, 8]]:  # the depth map and its colour bar span the colour map
        assert share(depth, colour, 20) > 0.0005
    assert sum(share(landmarks, colour, 30) for colour in viridis) > 0.005  # dots coloured by z


def test_a_preview_of_a_face_without_finite_values_says_so_without_warnings(real_face):
    result = bb.fit(real_face)
    maps = {k: v[0] for k, v in result.evaluate(PREVIEW_GRID, "position,normal,depth,mask").items()}
    broken = {k: np.full_like(v, np.inf) for k, v in maps.items() if k != "mask"}
    broken["mask"] = maps["mask"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = preview.render(preview.FACE_PANELS, broken, result.points[0] * 1e300, title="x")
    with Image.open(io.BytesIO(data)) as png:
        assert png.size == (3 * preview.PANEL_PIXELS, preview.PANEL_PIXELS)


def test_the_contact_sheet_shows_the_first_64_previewed_faces(tmp_path):
    rows = []
    for k in range(CONTACT_SHEET_LIMIT + 6):
        Image.new("RGB", (48, 16), (4 * k, 100, 200)).save(tmp_path / f"f{k}.png")
        rows.append({"id": f"f{k}", "status": "ok", "files": [f"f{k}.exr", f"f{k}.png"]})
    rows.insert(3, {"id": "bad", "status": "failed", "files": []})
    assert CONTACT_SHEET_LIMIT == 64
    assert write_contact_sheet(tmp_path, iter(rows)) == "contact_sheet.png"
    with Image.open(tmp_path / "contact_sheet.png") as sheet:
        width, height = sheet.size
        pixels = np.asarray(sheet.convert("RGB"))
    assert width == 8 * 480  # 64 tiles: 8 x 8
    tile = 160 + 18  # each 48 x 16 preview scaled to 480 wide, its name below
    assert height == 28 + 8 * tile  # 8 rows, a title ("64 of 70 faces") above
    last = pixels[28 + 7 * tile + 80, 7 * 480 + 240]
    assert tuple(last) == (4 * 63, 100, 200)  # the 64th face is the last tile


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """A folder fitted twice (the second run resumes): 6 good faces, then 3 more, 4 bad."""
    root = tmp_path_factory.mktemp("report")
    inputs = root / "in"
    inputs.mkdir()
    faces = bb.synthetic_faces(9, seed=3)
    faces[2, 5] = np.nan
    faces[7, 9, 1] = np.inf
    np.save(inputs / "faces.npy", faces[:6])
    (inputs / "bad.csv").write_text("id,x0,y0,z0\nq,1,oops,3\n")
    np.save(inputs / "short.npy", faces[0, :400])
    out = root / "out"

    def fit() -> dispatch.Summary:
        faces = dispatch.faces_from_files([inputs])
        options = OutputOptions(grid=bb.GridSpec(24))  # the default outputs: EXR maps
        return dispatch.run(faces, out, options=options, progress=False, pool="thread")

    first = fit()
    np.save(inputs / "more.npy", faces[6:])
    return out, first, fit()


def test_the_report_counts_groups_and_shows_the_worst_faces(batch):
    out, first, second = batch
    assert (first.ok, first.failed) == (5, 3)
    assert (second.ok, second.skipped, second.failed) == (2, 5, 4)
    page = (out / "report.html").read_text(encoding="utf-8")
    for kind, count in {"ok": 2, "skipped": 5, "failed": 4, "total": 11}.items():
        assert f'id="count-{kind}">{count}<' in page
    assert not re.search(r"https?://", page)  # self-contained: nothing fetched
    assert "<script" not in page and "<link" not in page
    sources = re.findall(r'src="([^"]*)"', page)
    assert len(sources) == 7 and all(s.startswith("data:image/png;base64,") for s in sources)
    # failures grouped by their masked reason
    nan_group = "N landmark(s) are NaN or inf (first: index N, value […])"
    assert f'<td class="num">2</td><td><b>{nan_group}</b>' in page
    assert "faces#2, more#1" in page
    assert "FILE: line N, column N (y0): &#x27;…&#x27; is not a number" in page
    assert "expected N (or N) MediaPipe Face Mesh landmarks, got N" in page
    # the worst faces, worst first
    shown = re.findall(r'<span class="rank">#\d+</span> ([^<]+)</div>', page)
    worst = sorted((r for r in rows_of(out) if r["status"] == "ok"), key=lambda r: -r["rmse_rel"])
    assert shown == [r["id"] for r in worst]
    assert "histogram of the RMSE" in page and "faces finished per second" in page
    assert "&quot;patches&quot;: [" in page and "<td>numpy</td>" in page  # the configuration


def test_the_report_is_remade_from_a_folder_and_a_folder_without_manifest_is_refused(
    batch, tmp_path
):
    out = batch[0]
    before = (out / "report.html").read_text()
    (out / "report.html").unlink()
    done = cli("report", str(out))
    assert done.returncode == 0, done.stderr
    assert str(out / "report.html") in done.stdout
    again = (out / "report.html").read_text()
    strip = re.compile(r"made \d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC")
    assert strip.sub("", again) == strip.sub("", before)
    assert report.write_report(out) == out / "report.html"
    done = cli("report", str(tmp_path))
    assert done.returncode == 2
    assert "has no manifest.jsonl: nothing to report" in done.stderr


def test_the_report_stays_small_and_its_state_bounded_for_long_manifests(tmp_path):
    started = 1.7e9
    (tmp_path / "config.json").write_text(json.dumps({"started": started, "fit": {}}))
    rng = np.random.default_rng(0)
    with manifest.Manifest(tmp_path) as rows:
        lines = []
        for k in range(20000):
            if k % 10 == 0:
                row = {"id": f"bad{k}", "status": "failed", "reason": f"cause c{k} of failure {k}"}
            else:
                share = float(rng.lognormal(-4, 0.3))
                row = {"id": f"f{k}", "status": "ok", "rmse": share, "rmse_rel": share}
                row |= {"holdout_rmse": 1.5 * share, "extent": 1.0, "files": ["../escape.exr"]}
            lines.append(manifest.line({**row, "t": started + k * 0.05}))
        rows.add_lines(lines)
        rows.add_lines(["{cut off\n"])
    tally = report._Tally(started)
    for row in manifest.stream(tmp_path):
        tally.add(row)
    assert (tally.ok, tally.failed, tally.rows) == (18000, 2000, 20000)
    assert len(tally.groups) == report.MAX_GROUPS + 1  # one per pattern, then "(other reasons)"
    assert tally.groups[report.OTHER]["count"] == 2000 - report.MAX_GROUPS
    assert len(tally.times.counts) <= report.MAX_TIME_BINS
    assert len(tally.worst) == report.WORST
    page = report.write_report(tmp_path).read_text()
    assert len(page) < 100_000  # no thumbnail: the file escapes the folder, so is not read
    assert "held-out RMSE" in page and "no map or preview to show" in page


def test_reasons_group_by_what_they_say():
    assert report.reason_group(
        "/data/a b/x.csv: line 3, column 6 (y1): 'oops' is not a number"
    ) == ("FILE FILE: line N, column N (y1): '…' is not a number")
    assert report.reason_group("face 'k7': 1 landmark(s) are NaN (value [0.1, inf, -2e-3])") == (
        "face '…': N landmark(s) are NaN (value […])"
    )
    assert report.reason_group("degenerate face: all x are equal (extent 0)") == (
        "degenerate face: all x are equal (extent N)"
    )


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


REQUIRED = "1" in (
    os.environ.get("BEZIER_BATCH_REQUIRE_CHROMIUM"),
    os.environ.get("BEZIER_BATCH_REQUIRE_BACKENDS"),
)


def test_the_report_renders_in_a_headless_browser(batch, tmp_path):
    browser = chromium()
    if browser is None:
        if REQUIRED:
            pytest.fail("chromium is required here (apt-get install -y chromium) but missing")
        pytest.skip("chromium not installed (apt-get install -y chromium): report not rendered")
    out = batch[0]
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
    ]
    url = (out / "report.html").resolve().as_uri()
    shot = tmp_path / "report.png"
    done = subprocess.run(
        [browser, *flags, f"--screenshot={shot}", "--window-size=1200,2000", url],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0 and shot.exists(), done.stderr[-2000:]
    if os.environ.get("BEZIER_BATCH_KEEP_SCREENSHOT"):
        shutil.copy(shot, os.environ["BEZIER_BATCH_KEEP_SCREENSHOT"])
    with Image.open(shot) as image:
        assert image.size == (1200, 2000)
        pixels = np.asarray(image.convert("RGB"))
    assert pixels.std() > 20  # not blank
    colours = {tuple(c) for c in pixels[::7, ::7].reshape(-1, 3)}
    assert len(colours) > 200  # text, charts and thumbnails, not a flat page
    green = (np.abs(pixels.astype(int) - (45, 164, 78)).max(axis=-1) < 20).mean()
    red = (np.abs(pixels.astype(int) - (207, 34, 46)).max(axis=-1) < 20).mean()
    assert green > 2e-4 and red > 2e-4  # the ok and failed cards' colour bars
    dom = subprocess.run(
        [browser, *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120
    )
    assert dom.returncode == 0, dom.stderr[-2000:]
    for kind, count in {"ok": 2, "skipped": 5, "failed": 4, "total": 11}.items():
        assert re.search(rf'id="count-{kind}">{count}</div>', dom.stdout), kind
    assert "bezier-batch report" in dom.stdout


def test_the_manifest_stream_reads_each_line_as_json_loads_does(tmp_path):
    texts = [
        '{"id": "a", "status": "ok", "rmse": 0.1, "files": []}\n',
        '  {"id": "leading space"}\n',
        '{"id": "trailing space"}  \n',
        '{"id": "nested", "m": {"x": [1, 2.5e-300, null, true]}}\n',
        '{"id": "cut off", "rmse": 0.\n',
        '{"id": "x"} {"id": "extra data"}\n',
        "[1, 2]\n",
        "\n",
        '{"id": "\\u00e9 \\"quoted\\""}\n',
        '{"id": "last, no newline"}',
    ]
    (tmp_path / manifest.NAME).write_text("".join(texts), encoding="utf-8")
    expected = []
    for text in texts:
        try:
            row = json.loads(text)
        except ValueError:
            continue
        if isinstance(row, dict):
            expected.append(row)
    assert [row["id"] for row in expected] == [
        "a",
        "leading space",
        "trailing space",
        "nested",
        'é "quoted"',
        "last, no newline",
    ]
    assert list(manifest.stream(tmp_path)) == expected
