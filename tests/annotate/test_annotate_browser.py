"""End to end in a real browser: Debian's chromium, headless, driven by Playwright (no browser download).

The test draws an episode whose object it knows (a red disk moving over a textured table, a distractor
square, a bar that occludes the disk mid-episode), clicks on it as an annotator would, propagates with the
progress bar, saves, and compares the saved alpha masks with the known object. Screenshots go to
``test-artifacts/annotate.png`` and ``test-artifacts/annotate_correction.png`` (``docs/annotate.png`` with
AFP_UPDATE_DOCS=1).
"""

from __future__ import annotations

import json
import os
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from annotate_helpers import iou
from PIL import Image

from afp.annotate.launch import LaunchOptions, create_app
from afp.annotate.server import make_server, url_of
from afp.annotate.synthetic import make_episode, prompt_points, write_frames

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture()
def served(tmp_path: Path):
    ep = make_episode(24, (96, 128), seed=7)
    frames = tmp_path / "tabletop" / "episode_007"
    write_frames(ep, frames)
    app = create_app(LaunchOptions(source=frames, out=tmp_path / "labels"))
    server = make_server(app, port=0)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    yield ep, url_of(server), tmp_path / "labels"
    server.shutdown()
    server.server_close()


def test_browser_annotate_propagate_save(served) -> None:
    from playwright.sync_api import expect, sync_playwright

    ep, url, out = served
    h, w = ep.masks.shape[1:]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=LAUNCH_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1360, "height": 860})
            console_errors: list[str] = []
            page.on("pageerror", lambda e: console_errors.append(str(e)))
            page.goto(url)
            expect(page.locator("#source-name")).to_contain_text("24 frames")
            expect(page.locator("#backend")).to_contain_text("random-walker")
            canvas = page.locator("#view")

            def click_image(x: float, y: float, negative: bool) -> None:
                box = canvas.bounding_box()
                assert box is not None
                with page.expect_response(lambda r: r.url.endswith("/api/points")) as resp:
                    canvas.click(position={"x": x / w * box["width"], "y": y / h * box["height"]},
                                 modifiers=["Shift"] if negative else [])
                assert resp.value.ok

            # rename the default layer, add a second (empty) layer, come back to the first
            name = page.locator("#layers li").first.locator("input.name")
            name.fill("red disk")
            with page.expect_response(lambda r: r.url.endswith("/api/layers")):
                name.press("Enter")
            page.locator("#new-layer").fill("gripper")
            with page.expect_response(lambda r: r.url.endswith("/api/layers")):
                page.locator("#add-layer").click()
            expect(page.locator("#layers li")).to_have_count(2)
            page.locator("#view").click(position={"x": 1, "y": 1}, trial=True)  # focus stays on the page
            page.keyboard.press("1")
            expect(page.locator("#layers li").first).to_have_class("current")

            for x, y, lab in prompt_points(ep.masks[0], n_pos=2, n_neg=3, seed=0):
                click_image(x, y, negative=lab == 0)
            # undo/redo from the keyboard: one extra point, taken back
            click_image(5, 5, negative=False)
            with page.expect_response(lambda r: r.url.endswith("/api/undo")):
                page.keyboard.press("Control+z")
            page.locator("#instruction").fill("push the red disk to the right")

            page.locator("#propagate").click()
            expect(page.locator("#progress-label")).to_contain_text("propagated in", timeout=120_000)
            page.keyboard.press("ArrowRight")
            page.keyboard.press("ArrowRight")
            expect(page.locator("#frame-label")).to_have_text("2 / 23")

            # A correction on another frame becomes a key frame; propagation is redone around it.
            page.locator("#scrubber").fill("13")
            expect(page.locator("#frame-label")).to_have_text("13 / 23")
            bar_x = w * (0.95 - 0.7 * 13 / 23)  # the occluding bar's centre (synthetic.make_episode)
            click_image(bar_x, float(ep.centers[13][1]), negative=True)
            expect(page.locator("#stale")).to_be_visible()
            expect(page.locator("#ticks span")).to_have_count(2)
            page.keyboard.press("p")
            expect(page.locator("#progress-label")).to_contain_text("propagated in", timeout=120_000)
            expect(page.locator("#stale")).to_be_hidden()
            page.keyboard.press("Home")
            expect(page.locator("#frame-label")).to_have_text("0 / 23")

            page.locator("#instruction").fill("push the red disk to the right, then stop")
            page.locator("#save").click()  # right after typing: Save sends the pending instruction first
            expect(page.locator("#status")).to_contain_text("saved 24 frames", timeout=60_000)
            page.wait_for_timeout(300)
            (REPO / "test-artifacts").mkdir(exist_ok=True)
            page.screenshot(path=str(REPO / "test-artifacts" / "annotate.png"), full_page=True)
            # For the docs: the correction frame, mid-occlusion, with its negative click on the bar.
            with page.expect_response(lambda r: "/api/overlay/13.png" in r.url):
                page.locator("#scrubber").fill("13")
            page.wait_for_timeout(300)
            # Tests never rewrite tracked files: docs/annotate.png is refreshed only with AFP_UPDATE_DOCS=1.
            docs_png = REPO / "docs" / "annotate.png" if os.environ.get("AFP_UPDATE_DOCS") == "1" else \
                REPO / "test-artifacts" / "annotate_correction.png"
            page.screenshot(path=str(docs_png), full_page=True)
            assert not console_errors, console_errors
        finally:
            browser.close()

    ep_dir = out / "tabletop" / "episode_007"
    meta = json.loads((ep_dir / "annotation.json").read_text())
    assert meta["instruction"] == "push the red disk to the right, then stop"
    assert (ep_dir / "task_description.txt").read_text() == "push the red disk to the right, then stop\n"
    assert [l["name"] for l in meta["layers"]] == ["red disk", "gripper"]
    assert meta["backends"]["segmenter"] == "random-walker" and meta["backends"]["propagator"] == "flow"
    assert len(meta["points"]["0"]["red disk"]) == 5  # the undone sixth point is not there
    assert meta["layers"][0]["key_frames"] == [0, 13] and not meta["propagation_stale"]
    alphas = np.stack([np.asarray(Image.open(ep_dir / "alpha" / f"{i:05d}.png"), np.float32) / 255 for i in range(24)])
    scores = [iou(a, g) for a, g in zip(alphas, ep.masks)]
    assert np.mean(scores) > 0.8 and min(scores) > 0.7, np.round(scores, 3)
    assert ((alphas > 0.02) & (alphas < 0.98)).any()  # continuous edges


def test_browser_shows_bad_source_message(tmp_path: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    folder = tmp_path / "frames"
    folder.mkdir()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(folder / "0.png")
    Image.fromarray(np.zeros((9, 8, 3), np.uint8)).save(folder / "1.png")
    server = make_server(create_app(LaunchOptions(source=folder, out=tmp_path / "labels")), port=0)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=LAUNCH_ARGS)
            try:
                page = browser.new_page()
                page.goto(url_of(server))
                expect(page.locator("#error")).to_be_visible()
                expect(page.locator("#error")).to_contain_text("mixed resolutions")
                expect(page.locator("#error")).to_contain_text("8x9")
            finally:
                browser.close()
    finally:
        server.shutdown()
        server.server_close()
