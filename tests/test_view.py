"""`transcamp view`: the page's content, its size bound, and the page itself in headless Chromium.

The browser tests need the Debian packages ``chromium`` and ``chromium-driver`` and the PyPI
package ``selenium`` (the ``test`` extra); they skip, naming what is missing, without them. With
``TRANSCAMP_SCREENSHOT=PATH`` the browser test also writes a screenshot of the page to ``PATH``
(docs/figures/view.png is made so).
"""

from __future__ import annotations

import base64
import csv
import os
import re
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from helpers import tiny_run, view_page_data

from transcamp import cli
from transcamp.datasets import load_section
from transcamp.evaluate import evaluate_run
from transcamp.graph.cache import GraphCache
from transcamp.io import read_rgb
from transcamp.refine.map import SceneMap
from transcamp.view import write_view
from transcamp.view.page import render_page
from transcamp.view.scene import (
    MAX_POINTS,
    PAGE_BOUND_MB,
    THUMB_BUDGET,
    THUMB_PX,
    Cameras,
    Estimate,
    EvalInfo,
    Images,
    ViewData,
    collect,
    encode_thumbnails,
    frustum_polylines,
    is_view_page,
    point_colours,
)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory, synth_scene):
    """A tiny transcamp run, its eval with --refine (raw and refined poses, refine.csv), and its page."""
    run_dir = tiny_run(tmp_path_factory, synth_scene)
    base = tmp_path_factory.mktemp("view")
    evaluate_run(run_dir, out_dir=base / "eval", device="cpu", progress=False, refine=True)
    page, notes = write_view(run_dir, base / "eval", base / "view.html")
    return run_dir, base / "eval", page, notes


def per_frame(eval_dir: Path) -> list[dict]:
    with open(eval_dir / "per_frame.csv", newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_page_holds_every_camera_and_works_offline(evaluated):
    run_dir, eval_dir, page, notes = evaluated
    text = page.read_text(encoding="utf-8")
    assert not re.search(r"<script[^>]+src=", text), "the page loads a script from outside"
    assert "Plotly.newPlot" in text and len(text) > 3_000_000  # plotly's bundle is inside
    data = view_page_data(page)
    rows = per_frame(eval_dir)
    assert data["frames"]["names"] == [r["name"] for r in rows]
    assert [e["label"] for e in data["estimates"]] == ["transcamp", "transcamp+refine"]
    refined = data["estimates"][1]
    np.testing.assert_allclose(refined["te"], [float(r["translation_error"]) for r in rows])
    np.testing.assert_allclose(data["estimates"][0]["te"], [float(r["raw_translation_error"]) for r in rows])
    assert [r["path"] for r in data["evals"][0]["rows"]] == [r["refine_path"] for r in rows]
    assert len(data["train"]["names"]) == 48 and len(data["thumbs"]) == 48 + 24
    thumb = cv2.imdecode(np.frombuffer(base64.b64decode(data["thumbs"][0].split(",", 1)[1]), np.uint8), 1)
    assert max(thumb.shape[:2]) == THUMB_PX
    # windows of 4 frames tile the 24 test frames; each frame's window holds it
    assert len(data["windows"]) == 6 and all(len(w["frames"]) == 4 for w in data["windows"])
    for k, w in enumerate(data["frames"]["window"]):
        assert k in data["windows"][w]["frames"]
    edges = [e for w in data["windows"] for e in w["edges"]]
    assert edges and all(0 < e[2] <= 1 and e[3] > 0 for e in edges)
    assert any(n.startswith("map: ") for n in notes)


def test_map_points_take_the_pixel_of_their_first_observation(evaluated):
    run_dir, eval_dir, page, _ = evaluated
    view = collect(run_dir, [eval_dir], max_points=50)
    assert len(view.points) == 50 and len(view.colours) == 50
    smap_file = next((run_dir.parent / "cache").rglob("map-*/map-*.npz"))
    train = _train_frames(run_dir)
    smap = SceneMap.load(smap_file, GraphCache(smap_file.parents[1], frames=train))
    keep = np.array([0, len(smap.points) // 2, len(smap.points) - 1])
    reader = Images(train, 64)
    colours, fallback = point_colours(smap, keep, reader.full)
    assert fallback == 0 and reader.small and all(max(im.shape[:2]) <= 64 for im in reader.small.values())
    images = {f.name: read_rgb(f.image) for f in train}
    for p, colour in zip(keep, colours):
        first = np.flatnonzero(smap.obs_point == p)[0]
        name = smap.names[smap.obs_view[first]]
        x, y = np.round(smap.cache.keypoints(name).original_xy()[smap.obs_kp[first]]).astype(int)
        assert colour == "#%02x%02x%02x" % tuple(images[name][y, x])
    # without the keypoints (no cache), each image gives its points one colour
    keep = np.arange(len(smap.points))
    smap.cache = None
    colours, fallback = point_colours(smap, keep, images.get)
    views = [int(smap.obs_view[np.flatnonzero(smap.obs_point == p)[0]]) for p in keep]
    assert fallback == len(keep) and len(set(views)) > 1
    assert len(set(zip(views, colours))) == len(set(views)) == len(set(colours))


def _train_frames(run_dir: Path):
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    return load_section(cfg["data"]).split("train")


def test_without_a_cached_map_the_page_draws_no_points_and_says_so(evaluated, tmp_path):
    run_dir, eval_dir, _, _ = evaluated
    page, notes = write_view(run_dir, eval_dir, tmp_path / "view.html", cache_dir=tmp_path / "empty-cache")
    assert any("no refinement map is cached" in n and "--build-map" in n for n in notes)
    assert any(n.startswith("no view graphs") for n in notes)
    text = page.read_text(encoding="utf-8")
    assert "no refinement map is cached" in text and "map (" not in text
    assert view_page_data(page)["windows"] == []


def test_thumbnails_shrink_to_their_budget():
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(20)]
    full = encode_thumbnails(noise, THUMB_PX, budget=10**9)
    small = encode_thumbnails(noise + [None], THUMB_PX, budget=sum(len(s) for s in full) // 4)
    assert sum(len(s) for s in small) <= sum(len(s) for s in full) // 4 and small[-1] == ""
    shape = cv2.imdecode(np.frombuffer(base64.b64decode(small[0].split(",", 1)[1]), np.uint8), 1).shape
    assert max(shape[:2]) < THUMB_PX


def test_frustum_corners_are_the_image_corners_at_depth():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    q = np.array([[1.0, 0, 0, 0], [np.nan] * 4])
    t = np.array([[1.0, 2, 3], [0, 0, 0]])
    lines = frustum_polylines(q, t, np.stack([K, K]), np.array([[100, 80], [100, 80]]), depth=2.0)
    assert lines.shape == (24, 3) and np.isnan(lines[12:]).all()
    np.testing.assert_allclose(lines[0], [1 - 1.0, 2 - 0.8, 5])      # pixel (0, 0) at z = 2
    np.testing.assert_allclose(lines[2], [1 + 1.0, 2 + 0.8, 5])      # pixel (w, h)
    np.testing.assert_allclose(lines[5], t[0])                       # the centre
    assert np.isnan(lines[7]).all() and np.isnan(lines[11]).all()


def test_a_1000_frame_capture_stays_under_the_stated_bound():
    """1,000 evaluated + 1,000 training frames, every thumbnail of noise (JPEG's worst case), the
    most map points, two estimates and windows of 8: the page stays under PAGE_BOUND_MB."""
    rng = np.random.default_rng(1)
    m = n = 1000
    images = [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(m + n)]
    thumbs = encode_thumbnails(images, THUMB_PX, THUMB_BUDGET)
    assert sum(len(s) for s in thumbs) <= THUMB_BUDGET

    def cams(k: int, offset: int) -> Cameras:
        q = rng.normal(size=(k, 4))
        return Cameras([f"seq-{i // 250:02d}/frame-{i:06d}.color.png" for i in range(k)], q / np.linalg.norm(
            q, axis=1, keepdims=True), rng.uniform(-5, 5, (k, 3)), np.tile(np.array(
                [[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), (k, 1, 1)), np.tile([640.0, 480], (k, 1)),
            list(range(offset, offset + k)), [f"seq-{i // 250:02d}" for i in range(k)])

    frames = cams(m, n)
    estimates = [Estimate(label, 0, refined, frames.q, frames.t + rng.normal(0, 0.1, (m, 3)),
                          rng.exponential(0.1, m), rng.exponential(2, m)) for label, refined in
                 (("transcamp", False), ("transcamp+refine", True))]
    row = {"path": "window", "reason": "accepted", "matches": "812", "inliers": "433", "window_inliers": "1204",
           "shift": "0.0123", "rotation_deg": "0.345"}
    windows = [{"frames": list(range(i, i + 8)), "edges": [[a, b, 0.5, 120] for a in range(8) for b in range(a + 1, 8)]}
               for i in range(0, m, 8)]
    view = ViewData("a 1,000-frame capture", "m", [], rng.uniform(-5, 5, (MAX_POINTS, 3)),
                    ["#%06x" % c for c in rng.integers(0, 2**24, MAX_POINTS)], cams(n, 0), frames, estimates,
                    [EvalInfo(Path("eval"), "transcamp", "summary\n" * 20, "", [row] * m)], windows,
                    [i // 8 for i in range(m)], thumbs, [500] * n)
    size = len(render_page(view).encode())
    print(f"page of the worst 1,000-frame case: {size / 1e6:.1f} MB")
    assert size <= PAGE_BOUND_MB * 10**6, f"{size / 1e6:.1f} MB"


def test_cli_errors_are_one_line(evaluated, tmp_path, capsys):
    run_dir, eval_dir, page, _ = evaluated
    assert cli.main(["view", str(run_dir), "--eval", str(tmp_path / "nothing"), "--out", str(tmp_path / "v.html")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"transcamp view: error: --eval {tmp_path / 'nothing'}: no such folder") and "\n" not in err
    other = tmp_path / "notes.html"
    other.write_text("<html>my notes</html>")
    assert cli.main(["view", str(run_dir), "--eval", str(eval_dir), "--out", str(other)]) == 2
    assert "is not a transcamp view page" in capsys.readouterr().err and other.read_text() == "<html>my notes</html>"
    assert cli.main(["view", str(run_dir), "--eval", str(eval_dir), "--out", str(page), "--quiet"]) == 0  # its own
    assert "wrote" in capsys.readouterr().out


def test_eval_writes_its_view_unless_told_not_to(evaluated, tmp_path, capsys):
    run_dir = evaluated[0]
    assert cli.main(["eval", "--run", str(run_dir), "--out", str(tmp_path / "a"), "--quiet", "--device", "cpu"]) == 0
    assert is_view_page(tmp_path / "a" / "view.html") and "view.html" in capsys.readouterr().out
    names = view_page_data(tmp_path / "a" / "view.html")["frames"]["names"]
    assert names == view_page_data(evaluated[2])["frames"]["names"]
    assert cli.main(["eval", "--run", str(run_dir), "--out", str(tmp_path / "b"), "--quiet", "--device", "cpu",
                     "--no-view"]) == 0
    assert not (tmp_path / "b" / "view.html").exists()


# --------------------------------------------------------------------------- in a real browser

@pytest.fixture(scope="module")
def browser():
    """Headless Chromium driven by Selenium (WebGL in software: SwiftShader)."""
    if CHROMIUM is None or DRIVER is None:
        pytest.skip("headless Chromium is not installed: apt-get install -y chromium chromium-driver")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed: pip install selenium")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-gl=angle",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1400,900"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    yield driver
    driver.quit()


def open_page(driver, page: Path, timeout: float = 30.0) -> None:
    driver.get(page.resolve().as_uri())
    end = time.monotonic() + timeout
    while not driver.execute_script("return !!(window.transcampView && window.transcampView.ready)"):
        assert time.monotonic() < end, "the page's script never started"
        time.sleep(0.1)


def js_precision(value) -> str:
    """``Number(value).toPrecision(4)``, as the page writes errors."""
    return np.format_float_positional(float(value), precision=4, unique=False, fractional=False, trim="k")


def scene_colours(driver) -> int:
    """Distinct colours in a screenshot of the scene's area."""
    png = driver.find_element("id", "scene").screenshot_as_png
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return len(np.unique(image.reshape(-1, 3), axis=0))


CLICK_GT = """
    const roles = window.transcampView.data.traces.clicks, gd = document.getElementById('scene');
    const gt = Number(Object.keys(roles).find(i => roles[i].kind === 'frame' && roles[i].estimate === undefined));
    gd.emit('plotly_click', {points: [{curveNumber: gt, pointNumber: arguments[0]}]});
    return document.getElementById('info').innerText;"""


def screenshot(driver, page: Path, path: str | Path) -> Path:
    """A screenshot of ``page`` with its middle frame clicked (the panel filled, its window's view
    graph drawn), written to ``path`` (PNG)."""
    open_page(driver, page)
    driver.execute_script(CLICK_GT, driver.execute_script("return Math.floor(window.transcampView.data.frames"
                                                          ".names.length / 2)"))
    time.sleep(1.0)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(path))
    return Path(path)


def test_page_in_headless_chromium(evaluated, browser):
    run_dir, eval_dir, page, _ = evaluated
    open_page(browser, page)
    time.sleep(0.5)
    severe = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not severe, severe
    assert browser.execute_script("return !!document.querySelector('#scene canvas')"), "no WebGL canvas"
    drawn = scene_colours(browser)
    rows = per_frame(eval_dir)
    counts = browser.execute_script("""
        const D = window.transcampView.data, gd = document.getElementById('scene');
        const roles = D.traces.clicks, gt = Object.keys(roles).find(i => roles[i].kind === 'frame' &&
            roles[i].estimate === undefined);
        const train = Object.keys(roles).find(i => roles[i].kind === 'train');
        return [D.frames.names.length, gd.data[gt].x.length, gd.data[train].x.length, D.train.names.length];""")
    assert counts == [len(rows), len(rows), 48, 48]
    # a click on a ground-truth camera (the event plotly sends) fills the panel
    k = 5
    text = browser.execute_script(CLICK_GT, k)
    row = rows[k]
    with open(eval_dir / "refine.csv", newline="", encoding="utf-8") as fh:
        report = next(r for r in csv.DictReader(fh) if r["name"] == row["name"])
    assert row["name"] in text and f"transcamp: path\t{report['path']}" in text
    assert f"transcamp+refine\t{js_precision(row['translation_error'])} m" in text
    assert f"transcamp: inliers\t{report['inliers']} of {report['matches']} matches" in text
    assert re.search(r"window\t1 \(4 frames, \d+ edges\)", text), text
    assert browser.execute_script("return document.getElementById('thumb').src.startsWith('data:image/jpeg')")
    text = browser.execute_script("""
        const roles = window.transcampView.data.traces.clicks, gd = document.getElementById('scene');
        const train = Number(Object.keys(roles).find(i => roles[i].kind === 'train'));
        gd.emit('plotly_click', {points: [{curveNumber: train, pointNumber: 0}]});
        return document.getElementById('info').innerText;""")
    assert "training view" in text and browser.execute_script("return window.transcampView.data.train.names[0]") in text
    # the error filter keeps the frames whose error is above it
    threshold = float(np.median([float(r["raw_translation_error"]) for r in rows]))
    shown = browser.execute_script("""
        const box = document.getElementById('f-te'); box.value = arguments[0];
        box.dispatchEvent(new Event('input')); return document.getElementById('f-count').textContent;""", threshold)
    above = sum(max(float(r["translation_error"]), float(r["raw_translation_error"])) > threshold for r in rows)
    assert shown == f"showing {above} of {len(rows)} evaluated frames"
    # the canvas draws the data: hiding every trace leaves fewer colours
    browser.execute_script("""const gd = document.getElementById('scene');
        Plotly.restyle(gd, {visible: false}, gd.data.map((_, i) => i));""")
    time.sleep(0.5)
    blank = scene_colours(browser)
    print(f"distinct colours in the scene: {drawn} drawn, {blank} with every trace hidden")
    assert blank < drawn - 50, (blank, drawn)
    assert not [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    if os.environ.get("TRANSCAMP_SCREENSHOT"):  # (TRANSCAMP_SCREENSHOT_PAGE: another page, e.g. the demo's)
        shown = Path(os.environ.get("TRANSCAMP_SCREENSHOT_PAGE") or page)
        screenshot(browser, shown, os.environ["TRANSCAMP_SCREENSHOT"])
