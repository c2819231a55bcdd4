"""``blinr report``: timeline events, the report folder, and the pages in a real browser (headless Chromium)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest

from blinr.cli import main
from blinr.report import build_report
from blinr.report.timeline import build_timeline

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


def _track(tid, x, state="tracked", reported=True, **kw):
    return {"track_id": tid, "box": [x, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], "state": state, "reported": reported, "label": "car", **kw}


def test_timeline_marks_switches_fragmentations_and_false_tracks():
    # GT "a" at x=0 and "b" at x=20 in frames 0-4; track 1 follows a, then track 3 takes a over (switch at 3);
    # track 2 follows b, misses frame 2 (fragmentation at 3); track 9 is reported far from any GT
    gt = {f: [("a", np.array([0.0, 0, 0, 4, 2, 1.5, 0])), ("b", np.array([20.0, 0, 0, 4, 2, 1.5, 0]))] for f in range(5)}
    recs = {
        0: {"tracks": [_track(1, 0.2), _track(2, 20.1), _track(9, 60.0)]},
        1: {"tracks": [_track(1, 0.1), _track(2, 20.0), _track(9, 61.0)]},
        2: {"tracks": [_track(1, 0.3), _track(2, 25.0, state="lost", reported=False)]},
        3: {"tracks": [_track(1, 9.0, state="removed", reported=False, removed_reason="lost_too_long"),
                       _track(3, 0.0, state="new"), _track(2, 20.2)]},
        4: {"tracks": [_track(3, 0.1), _track(2, 19.9)]},
    }
    tl = build_timeline(recs, gt)
    kinds = {(e.kind, e.frame, e.track_id) for e in tl.events}
    assert ("id_switch", 3, 3) in kinds and ("fragmentation", 3, 2) in kinds and ("false_track", 0, 9) in kinds
    assert ("end", 3, 1) in kinds and ("birth", 3, 3) in kinds
    assert not any(k == "id_switch" and t != 3 for k, _, t in kinds)
    assert tl.gt_of[(4, 3)] == "a" and tl.alive[2] == [0, 1, 2, 3, 4] and tl.reported[2] == [0, 1, 3, 4]
    no_gt = build_timeline(recs, None)
    assert {e.kind for e in no_gt.events} == {"birth", "end"}


@pytest.fixture(scope="module")
def inr_run(tmp_path_factory) -> Path:
    """A real INR run of a 4-frame synthetic sequence with ground truth (blinr sequence folder)."""
    from blinr.datasets.sequence import write_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.synthetic import make_scenario, make_sequence

    root = tmp_path_factory.mktemp("report_run")
    seq = make_sequence(make_scenario(2, frames=4, width=240, height=135), root / "seq" / "images")
    write_sequence(root / "seq", seq, simulate_detections(seq, seed=0))
    assert main(["track", "sequence", "--path", str(root / "seq"), "--method", "inr", "--out", str(root / "run")]) == 0
    return root / "run"


@pytest.fixture(scope="module")
def report(inr_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "rep"
    rep = build_report(inr_run, out)
    assert rep.frames == 4 and rep.bytes > 0
    return out


def test_report_folder(report, inr_run):
    html = (report / "index.html").read_text()
    assert "AMOTA" in html.upper() and "Track timeline" in html and html.count('href="frames/') >= 4
    marker = json.loads((report / "report.json").read_text())
    assert marker["frames"] == 4 and Path(marker["run"]) == inr_run.resolve()
    page = (report / "frames" / "000002.html").read_text()
    assert "Decisions" in page and 'id="track-' in page and "optimisation strip" in page
    # every fit has an optimisation strip with the photo and its stages
    rec = json.loads((inr_run / "frames" / "000002.json").read_text())
    strips = [report / "assets" / f"strip_000002_d{f['detection_index']:03d}.jpg" for f in rec["fits"]]
    assert strips and all(p.is_file() for p in strips)
    assert "stage_labels" in rec["fits"][0] and len(rec["fits"][0]["stage_labels"]) >= 3


def test_report_refuses_to_overwrite(report, inr_run, tmp_path, capsys):
    assert main(["report", str(inr_run), "--out", str(report)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "a.txt").write_text("keep")
    assert main(["report", str(inr_run), "--out", str(mine), "--overwrite"]) == 2
    assert "not a blinr report" in capsys.readouterr().err and (mine / "a.txt").read_text() == "keep"


def _local_target(page: Path, url: str) -> tuple[Path, str] | None:
    u = urlparse(url)
    if u.scheme not in ("", "file"):
        return None
    path = Path(unquote(u.path)) if u.scheme == "file" else (page.parent / unquote(u.path) if u.path else page)
    return path.resolve(), u.fragment


def check_pages(driver, root: Path) -> list[str]:
    """Load every page of the report at ``root``; return what is wrong: an image that did not load, a link to
    a missing file or anchor, a console error (script errors, failed loads)."""
    problems = []
    for page in [root / "index.html", *sorted((root / "frames").glob("*.html"))]:
        driver.get(page.resolve().as_uri())
        for entry in driver.get_log("browser"):
            if entry.get("level") == "SEVERE":
                problems.append(f"{page.name}: console: {entry.get('message')}")
        for src in driver.execute_script(
                "return Array.from(document.images).filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src)"):
            problems.append(f"{page.name}: image did not load: {src}")
        links = driver.execute_script("return Array.from(document.querySelectorAll('a[href]')).map(a => a.getAttribute('href'))")
        for href in links:
            target = _local_target(page, href)
            if target is None:
                problems.append(f"{page.name}: link leaves the report: {href}")
                continue
            path, frag = target
            if not path.is_file():
                problems.append(f"{page.name}: broken link: {href}")
            elif frag and f'id="{frag}"' not in path.read_text():
                problems.append(f"{page.name}: link to a missing anchor: {href}")
    return problems


@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("headless Chromium not installed (Debian: apt-get install chromium chromium-driver; .ci/run does)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (pip install -e '.[test]')")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1300,1600"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    yield driver
    driver.quit()


def test_report_in_a_real_browser(report, browser, tmp_path):
    assert check_pages(browser, report) == []
    browser.get((report / "frames" / "000002.html").resolve().as_uri())
    shot = tmp_path / "frame2.png"
    browser.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000


def test_browser_check_catches_a_missing_image_and_a_broken_link(report, browser, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(report, broken)
    (broken / "assets" / "bev_000001.png").unlink()
    idx = broken / "index.html"
    idx.write_text(re.sub(r'href="frames/000003\.html"', 'href="frames/999999.html"', idx.read_text(), count=1))
    problems = check_pages(browser, broken)
    assert any("bev_000001.png" in p for p in problems), problems
    assert any("999999.html" in p for p in problems), problems


def test_bird_eye_view_is_framed_on_the_objects_and_titled_by_what_it_draws():
    from blinr.report.images import bev_frame, bev_title

    rec = {"tracks": [_track(1, 110.0), _track(2, 118.0, reported=False)], "fits": [{"box": [112.0, 4, 0, 4, 2, 1.5, 0]}],
           "detections": [{"box": [140.0, 0, 0, 4, 2, 1.5, 0]}]}
    centre, half = bev_frame(rec, np.array([100.0, 0.0]))
    assert 10 <= half <= 14 and abs(centre[0] - 106) < 1 and abs(centre[1] - 2) < 1  # camera, track 1 and the fit, 6 m margin
    assert bev_frame({"tracks": []}, np.array([0.0, 0.0]))[1] == 10.0  # nothing: 10 m around the camera
    assert bev_frame({"detections": [{"box": [300.0, 0, 0, 4, 2, 1.5, 0]}]}, np.zeros(2))[1] == 10.0  # beyond 50 m: left out
    assert "GT" not in bev_title(rec, 3, None) and bev_title(rec, 3, [("a", np.zeros(7))]).startswith("frame 3: GT black")
    assert "tracks coloured" in bev_title(rec, 3, None) and "tracks" not in bev_title({"tracks": []}, 3, None)


def test_loss_curve_has_axes_and_the_timeline_fills_the_page(report):
    from blinr.report.images import loss_svg
    from blinr.report.pages import PAGE_WIDTH

    svg = loss_svg([3.0, 2.0, 1.5])
    assert "<path" in svg and ">3</text>" in svg and ">1.5</text>" in svg and ">step</text>" in svg and ">loss</text>" in svg
    assert all(f">{k}</text>" in svg for k in range(3))
    html = (report / "index.html").read_text()
    assert re.search(rf'<svg class="timeline" width="{PAGE_WIDTH}"', html)


def test_track_appearance_patches_are_over_the_photo(report):
    import cv2

    renders = sorted((report / "assets").glob("render_*.jpg"))
    assert renders
    for r in renders:
        img = cv2.imread(str(r)).astype(float)
        photo = cv2.imread(str(r.with_name(r.name.replace("render_", "photo_")))).astype(float)
        # the window's corners hold no car: there the render shows the photo (it was black)
        for y, x in ((1, 1), (1, -2), (-2, 1), (-2, -2)):
            assert np.abs(img[y, x] - photo[y, x]).max() < 40, r.name


def test_camera_views_fill_the_page_in_a_real_browser(report, browser):
    browser.set_window_size(1400, 1000)
    browser.get((report / "frames" / "000002.html").resolve().as_uri())
    shown, page = browser.execute_script(
        "const i = document.querySelector('img.wide'); return [i.getBoundingClientRect().width, document.body.clientWidth]")
    assert shown >= 0.95 * page > 1000
