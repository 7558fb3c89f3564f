"""Every mode's report.json has the same envelope (pipeline/include/psfcam/pipeline/report.hpp):
schema, mode, status, total_ms and stages [{name, ms, metrics, model}], from `psfcam process` on small
simulated sessions of each mode, with the defaults a user gets."""

import json
import os
import subprocess
import tempfile
import unittest

from daemon_fixture import PSFCAM

SMALL = ["--set", "width=160", "--set", "height=128"]

# mode → (scene, `psfcam process` subcommand, its extra arguments, stages that must be reported)
MODES = {
    "sweep": ("plane", "sweep", [], {"stabilise", "all_in_focus", "confidence"}),
    "coded_pair": ("plane", "coded-pair", ["--blur-range", "0:6"], {"register", "hypotheses", "refine", "outputs"}),
    "coded_single": ("plane", "coded-single", ["--set", "blur_range=0:6"], {"blur_search_and_deblur", "outputs"}),
    "diffusion_pair": ("cards", "diffusion-pair", [], {"reflection", "diffusion_search", "depth"}),
}

# mode → the model-order decisions its report.json must name (model_order)
DECISIONS = {
    "sweep": {"motion_model", "noise_prefilter", "coarse_tier", "pyramid_levels", "fill", "fill_refine",
              "edge_refine", "edge_local", "edge_local_wide"},
    "coded_pair": {"registration", "hypotheses", "prior", "noise"},
    "coded_single": {"blur", "prior"},
    "diffusion_pair": {"sizes", "profile", "reflection", "noise"},
}


def run(*args):
    r = subprocess.run([PSFCAM, "--quiet", *args], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise AssertionError(f"psfcam {' '.join(args)} failed ({r.returncode}): {r.stderr}")
    return r


class ReportSchemaTest(unittest.TestCase):
    def test_every_mode_writes_the_shared_envelope(self):
        with tempfile.TemporaryDirectory() as tmp:
            for mode, (scene, command, extra, stages) in MODES.items():
                with self.subTest(mode=mode):
                    session = os.path.join(tmp, "s-" + mode)
                    out = os.path.join(tmp, "o-" + mode)
                    run("simulate", scene, "--mode", mode, "--out", session, *SMALL)
                    run("process", command, "-i", session, "-o", out, *extra)
                    with open(os.path.join(out, "report.json")) as f:
                        report = json.load(f)
                    self.assertEqual(report["schema"], "psfcam.report/1")
                    self.assertEqual(report["mode"], mode)
                    self.assertEqual(report["status"], "complete")
                    self.assertIsInstance(report["total_ms"], (int, float))
                    self.assertGreater(report["total_ms"], 0)
                    self.assertIsInstance(report["stages"], list)
                    names = []
                    for st in report["stages"]:
                        self.assertEqual(set(st), {"name", "ms", "metrics", "model"}, st)
                        self.assertIsInstance(st["name"], str)
                        self.assertGreaterEqual(st["ms"], 0)
                        self.assertIsInstance(st["metrics"], dict)
                        self.assertIsInstance(st["model"], dict)
                        names.append(st["name"])
                    self.assertTrue(stages <= set(names), f"{mode}: stages {names} lack {stages - set(names)}")
                    # The stages ran inside the run: their times cannot add up to more than its total.
                    self.assertLessEqual(sum(st["ms"] for st in report["stages"]), report["total_ms"] * 1.01)
                    self.check_model_order(mode, report)
                    # The old per-mode timing keys are gone.
                    for old in ("time_s", "seconds"):
                        self.assertNotIn(old, report)

    def check_model_order(self, mode, report):
        """Every model-order choice made from the data is named with its criterion and measurement."""
        decisions = {d["decision"]: d for d in report["model_order"]}
        self.assertEqual(set(decisions), DECISIONS[mode], mode)
        for d in report["model_order"]:
            self.assertEqual(set(d), {"decision", "chosen", "criterion", "measured"}, d)
            self.assertTrue(d["criterion"], d)
        if mode == "sweep":  # a plane: one depth, no holes to fill, no depth edges
            for skipped in ("fill", "fill_refine", "edge_refine"):
                self.assertIs(decisions[skipped]["chosen"], False, decisions[skipped])
        if mode == "coded_pair":
            self.assertEqual(decisions["hypotheses"]["chosen"], report["hypotheses_used"])
            self.assertEqual(decisions["prior"]["chosen"]["scale"], report["prior"]["scale"])
        if mode == "diffusion_pair":
            self.assertEqual(decisions["sizes"]["chosen"]["count"], report["search"]["sizes_px"]["count"])
            self.assertEqual(decisions["profile"]["chosen"], report["diffuser"]["profile"])


if __name__ == "__main__":
    unittest.main()
