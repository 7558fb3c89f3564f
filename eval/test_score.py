"""The miss attribution's pixel classes (score.pixel_classes, class_scores, card_texture) on maps
whose answer is known. Run by ctest (integration.eval_score) or by hand:
/usr/bin/python3 -m unittest -v eval/test_score.py"""

import os
import sys
import unittest

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import score  # noqa: E402

N = 128  # the frame; score.inner drops score.BORDER px on every side


def step_scene():
    """Truth: index 2 left of column 64, 6 from it; sharp: white noise of std 0.1 on the left half,
    a constant on the right."""
    truth = np.where(np.arange(N)[None, :] < 64, 2.0, 6.0) * np.ones((N, 1))
    rng = np.random.default_rng(1)
    sharp = np.where(np.arange(N)[None, :] < 64, 0.5 + 0.1 * rng.standard_normal((N, N)), 0.4)
    return truth, sharp


class PixelClasses(unittest.TestCase):
    def test_edge_zone_and_textureless_follow_the_truth(self):
        truth, sharp = step_scene()
        c = score.pixel_classes(truth, sharp, jump=1.0)
        cols = np.arange(N)[score.BORDER:N - score.BORDER]
        # the jump lies between columns 63 and 64: both are marked, the zone reaches EDGE_RADIUS beyond
        in_zone = (cols >= 63 - score.EDGE_RADIUS) & (cols <= 64 + score.EDGE_RADIUS)
        np.testing.assert_array_equal(c["edge"].all(axis=0), in_zone)
        np.testing.assert_array_equal(c["edge"].any(axis=0), in_zone)
        # right of the zone the sharp image is flat, left of it textured (std 0.1 ≫ FLAT_STD)
        self.assertTrue(c["textureless"][:, cols > 64 + score.EDGE_RADIUS].all())
        self.assertFalse(c["textureless"][:, cols < 63 - score.EDGE_RADIUS - score.FLAT_WINDOW].any())
        total = c["edge"].astype(int) + c["textureless"] + c["rest"]
        self.assertTrue((total == 1).all())  # a partition

    def test_a_slope_is_not_an_edge(self):
        truth = np.tile(np.linspace(0, 10, N), (N, 1))  # 0.08 frame per pixel
        sharp = np.random.default_rng(2).uniform(0, 1, (N, N))
        self.assertFalse(score.pixel_classes(truth, sharp, jump=1.0)["edge"].any())

    def test_class_scores_count_where_the_errors_are(self):
        truth, sharp = step_scene()
        est = truth.copy()
        est[:, 60:68] += 3.0  # wrong inside the edge zone only
        conf = np.where(np.arange(N)[None, :] >= 64, 0.2, 0.9) * np.ones((N, 1))
        c = score.class_scores(est, truth, sharp, jump=1.0, conf=conf)
        rows = N - 2 * score.BORDER
        self.assertEqual(c["edge"]["pixels"] - c["edge"]["right"], 8 * rows)
        self.assertEqual(c["textureless"]["right"], c["textureless"]["pixels"])
        self.assertEqual(c["rest"]["right"], c["rest"]["pixels"])
        # the right half has confidence 0.2: all its textureless pixels, right, are low-confidence
        self.assertEqual(c["textureless"]["low_conf"], c["textureless"]["pixels"])
        self.assertEqual(c["textureless"]["low_conf_right"], c["textureless"]["pixels"])
        self.assertEqual(c["rest"]["low_conf"], 0)


class CardTexture(unittest.TestCase):
    def test_a_flat_card_has_no_texture(self):
        card = np.where(np.arange(N)[None, :] < 64, 0, 1) * np.ones((N, 1), int)
        rng = np.random.default_rng(3)
        clear = np.where(card == 0, 0.5 + 0.05 * rng.standard_normal((N, N)), 0.5)
        tex = score.card_texture(clear, card, 2)
        self.assertGreater(tex[0], 0.02)  # white noise keeps most of its std through the high-pass
        self.assertLess(tex[1], 1e-6)  # the Gaussian of the high-pass reaches 6 px; the erosion 15


if __name__ == "__main__":
    unittest.main()
