"""The viewer in a real browser (Debian chromium + chromium-driver + python3-selenium): psfcamd on
the simulated staircase with HTTP on a free port; the page loads, a capture started from the page
completes, a click on a step ends on that step's in-focus frame, the reference charts show beside
the runs chart, no console errors. Skips only where chromium cannot start."""

import json
import os
import shutil
import socket
import tempfile
import time
import unittest
import urllib.request

from daemon_fixture import BUILD, Daemon, small_rig

try:
    from selenium import webdriver
    from selenium.common.exceptions import WebDriverException
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select
except ImportError as e:  # a missing package is a broken install, not a reason to skip
    raise ImportError(f"python3-selenium is needed for the browser test (scripts/install-deps.sh): {e}")

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
SCREENSHOT = os.environ.get("PSFCAM_VIEWER_SCREENSHOT", os.path.join(BUILD, "viewer-screenshot.png"))
# The staircase (sim/src/scene.cpp): 8 fronto-parallel steps from near (left) to far (right), step
# i covering x in [W i/8, W (i+1)/8) at depth near + (far - near) i/7.
STEPS, NEAR_M, FAR_M = 8, 0.45, 1.5
WIDTH, HEIGHT = 320, 256


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def staircase_rig():
    rig = small_rig("sim-voicecoil", WIDTH, HEIGHT)
    rig["scene"] = {"name": "staircase", "texture": "strong", "seed": 1, "near_m": NEAR_M, "far_m": FAR_M}
    return rig


def start_chromium(profile):
    if not os.path.exists(CHROMIUM) or not os.path.exists(CHROMEDRIVER):
        raise unittest.SkipTest(f"chromium cannot start: {CHROMIUM} or {CHROMEDRIVER} is missing")
    opts = webdriver.ChromeOptions()
    for a in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1400,1000"):
        opts.add_argument(a)
    opts.binary_location = CHROMIUM
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    try:
        return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    except WebDriverException as e:
        raise unittest.SkipTest(f"chromium cannot start: {e.msg}")


def expected_frames(frames, depth_m):
    """The frames a click on a plane at `depth_m` may end on: the frame nearest in inverse depth, or
    either neighbour when the depth lies within a quarter frame of their midpoint (the index map
    finds a textured plane's frame to well within a quarter frame; the click rounds it)."""
    q = [0.0 if f.get("focus_distance_m") is None else 1.0 / f["focus_distance_m"] for f in frames]
    target = 1.0 / depth_m
    for i in range(len(q) - 1):
        lo, hi = sorted((q[i], q[i + 1]))
        if lo <= target <= hi:
            e = i + (target - q[i]) / (q[i + 1] - q[i])
            frac = e - int(e)
            return {int(e), int(e) + 1} if abs(frac - 0.5) < 0.25 else {round(e)}
    return {0 if abs(target - q[0]) < abs(target - q[-1]) else len(q) - 1}


class ViewerInBrowser(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.profile = tempfile.mkdtemp(prefix="psfcam-chromium-")
        cls.driver = start_chromium(cls.profile)
        cls.port = free_port()
        cls.d = Daemon(rig=staircase_rig(), overrides={"http": {"enabled": True, "listen": f"127.0.0.1:{cls.port}"}})
        cls.d.start()
        cls.url = f"http://127.0.0.1:{cls.port}/"
        cls.driver.get(cls.url)

    @classmethod
    def tearDownClass(cls):
        cls.driver.quit()
        cls.d.cleanup()
        shutil.rmtree(cls.profile, ignore_errors=True)

    def js(self, expr):
        return self.driver.execute_script(f"return {expr};")

    def wait_js(self, expr, timeout, what):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.js(expr):
                return
            time.sleep(0.1)
        seen = self.js("window.psfcam && JSON.stringify(psfcam.state, (k, v) => (k === 'maps' ? Object.keys(v) : v))")
        raise AssertionError(f"timed out after {timeout} s waiting for {what}: {seen}")

    def click_pixel(self, x, y):
        canvas = self.driver.find_element(By.ID, "view")
        w, h = self.js("[document.getElementById('view').width, document.getElementById('view').height]")
        rect = canvas.rect
        ox = (x + 0.5) * rect["width"] / w - rect["width"] / 2
        oy = (y + 0.5) * rect["height"] / h - rect["height"] / 2
        ActionChains(self.driver).move_to_element_with_offset(canvas, int(round(ox)), int(round(oy))).click().perform()

    def test_1_page_loads_with_the_controls(self):
        self.assertEqual(self.driver.title, "psfcam viewer")
        self.wait_js("window.psfcam && psfcam.state.authorised", 20, "the WebSocket and system.hello")
        self.assertTrue(self.driver.find_element(By.ID, "controls").is_displayed())

    def test_2_a_capture_started_from_the_page_completes(self):
        self.wait_js("psfcam.state.authorised", 20, "the controls")
        Select(self.driver.find_element(By.ID, "mode")).select_by_value("sweep")
        self.driver.find_element(By.ID, "params").clear()
        self.driver.find_element(By.ID, "params").send_keys('{"z_min_m": 0.4}')
        self.driver.find_element(By.ID, "start").click()
        self.wait_js("psfcam.state.lastDone && psfcam.state.lastDone.kind === 'capture'", 240, "the capture's event.done")
        done = self.js("psfcam.state.lastDone")
        self.assertEqual(done["state"], "done", done)
        self.assertGreater(self.js("psfcam.state.live.frames"), 2, "the live view saw the frames as they were exposed")
        self.wait_js(f"psfcam.state.session === '{done['session']}' && psfcam.state.frameCount > 0 && "
                     "psfcam.state.framesLoaded === psfcam.state.frameCount && psfcam.state.maps.index", 60,
                     "the finished session opened with its frames and index map")
        filled = self.js("document.querySelectorAll('#slots span.filled').length")
        self.assertEqual(filled, self.js("psfcam.state.live.slots"), "every slot of the plan filled")

    def test_3_a_click_on_a_step_ends_on_its_in_focus_frame(self):
        self.wait_js("psfcam.state.maps && psfcam.state.maps.index && psfcam.state.framesLoaded === psfcam.state.frameCount "
                     "&& psfcam.state.frameCount > 0", 60, "a refocusable session")
        session = self.js("psfcam.state.session")
        with urllib.request.urlopen(f"{self.url}api/sessions/{session}", timeout=10) as r:
            frames = json.load(r)["meta"]["frames"]
        for step in (0, STEPS - 2):  # towards the near end, then back towards the far end
            before = self.js("psfcam.state.current")
            x, y = int(WIDTH * (step + 0.5) / STEPS), HEIGHT // 2
            self.click_pixel(x, y)
            self.wait_js("psfcam.state.target !== null && !psfcam.state.animating && psfcam.state.lastPath "
                         f"&& psfcam.state.lastPath[0] === {before}", 30, "the refocus transition")
            current, target, path = self.js("[psfcam.state.current, psfcam.state.target, psfcam.state.lastPath]")
            depth = NEAR_M + (FAR_M - NEAR_M) * step / (STEPS - 1)
            self.assertEqual(current, target)
            self.assertIn(target, expected_frames(frames, depth), f"step {step} at {depth:.3f} m, frames {frames}")
            self.assertEqual(path, list(range(before, target + (1 if target >= before else -1), 1 if target >= before else -1)),
                             "the transition shows every frame in between")
        ActionChains(self.driver).move_to_element(self.driver.find_element(By.ID, "view")).perform()
        readout = self.driver.find_element(By.ID, "readout").text
        self.assertIn("depth", readout)
        self.assertIn("index", readout)
        self.assertIn("confidence", readout)
        os.makedirs(os.path.dirname(os.path.abspath(SCREENSHOT)), exist_ok=True)
        self.driver.save_screenshot(SCREENSHOT)

    def test_4_the_depth_map_has_a_colour_bar(self):
        self.wait_js("psfcam.state.maps && psfcam.state.maps.depth", 30, "the depth map")
        self.driver.find_element(By.CSS_SELECTOR, "#views button[data-view='depth']").click()
        self.wait_js("psfcam.state.view === 'depth'", 5, "the depth view")
        self.assertTrue(self.driver.find_element(By.ID, "colorbar").is_displayed())
        self.assertIn("(m)", self.driver.find_element(By.ID, "bar-unit").text)

    def test_5_the_runs_chart_has_the_capture_at_its_report_figures(self):
        session = self.js("psfcam.state.lastDone && psfcam.state.lastDone.session")
        self.assertTrue(session, "test 2's capture")
        self.wait_js(f"psfcam.state.runs.some((r) => r.session === '{session}')", 30, "the capture on the runs chart")
        run = self.js(f"psfcam.state.runs.find((r) => r.session === '{session}')")
        with urllib.request.urlopen(f"{self.url}api/sessions/{session}", timeout=10) as r:
            report = json.load(r)["report"]
        stage = next(s for s in report["stages"] if s["name"] == "calibrate_confidence")
        self.assertAlmostEqual(run["expected"], stage["model"]["mean_confidence"], places=6)
        self.assertAlmostEqual(run["seconds"], report["total_ms"] / 1000.0, places=6)
        self.assertEqual(run["state"], report["regime"]["state"])
        self.assertTrue(self.driver.find_element(By.ID, "runs").is_displayed())

    def test_6_the_charts_panel_shows_the_reference_charts_beside_the_runs(self):
        loaded = ("Array.from(document.querySelectorAll('#chart-groups details[data-group=\"speed-accuracy\"] img'))"
                  ".filter((i) => i.complete && i.naturalWidth > 0).length")
        self.wait_js(f"{loaded} > 0", 30, "a reference chart loaded")
        with urllib.request.urlopen(f"{self.url}api/charts", timeout=10) as r:
            listing = json.load(r)
        frontier = [c for c in listing["charts"] if c["group"] == "speed-accuracy"]
        self.assertGreaterEqual(len(frontier), 3)
        self.wait_js(f"{loaded} === {len(frontier)}", 30, "every speed-accuracy chart loaded")
        charts = self.driver.find_element(By.ID, "charts")
        self.assertTrue(charts.is_displayed())
        self.assertTrue(self.driver.find_element(By.ID, "runs").is_displayed())
        self.assertEqual(self.js("document.getElementById('charts').parentElement.id"), "compare")
        groups = self.js("Array.from(document.querySelectorAll('#chart-groups details')).map((d) => d.dataset.group)")
        for group in ("speed-accuracy", "breakdown", "calibration"):
            self.assertIn(group, groups)
        first = frontier[0]
        caption = self.js(f"document.querySelector('#chart-groups figure[data-chart=\"{first['name']}\"] figcaption').textContent")
        self.assertIn(first["caption"], caption)
        self.assertIn(first["title"], caption)
        # The open session is a sweep: its mode's charts are outlined.
        self.assertEqual(self.js("document.querySelector(`#chart-groups figure[data-chart='frontier-sweep']`).classList.contains('match')"),
                         self.js("psfcam.state.mode === 'sweep'"))

    def test_7_no_console_errors(self):
        logs = self.driver.get_log("browser")
        severe = [l for l in logs if l["level"] == "SEVERE"]
        self.assertEqual(severe, [], severe)


if __name__ == "__main__":
    unittest.main()
