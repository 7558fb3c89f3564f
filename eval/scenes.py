"""Scenes of the independent evaluation: real photographs (scikit-image's bundled data images) laid
on designed depth structures with exact ground truth.

A scene is a list of layers back to front. Each layer has a photograph as radiance (linear light),
a coverage alpha and a depth coordinate u per pixel: u = 0 at the scene's nearest depth and 1 at its
farthest, linear in inverse depth (where blur is linear). Each method maps u to its own depth range
(sweep 0.4–2.0 m, coded pair 0.8–1.8 m). Depth-from-diffusion scenes are stacks of cards at depths
in mm behind the diffuser (cards_scenes).
"""

import numpy as np
from skimage import data, transform



def srgb_to_linear(v):
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def photo(name, shape, lo=0.03, hi=0.9):
    """Photograph `name` as linear luminance on `shape` (centre crop to the aspect, then resize)."""
    img = getattr(data, name)().astype(np.float64)
    if img.ndim == 3:
        img = img[..., :3] / 255.0
        lin = srgb_to_linear(img)
        lum = 0.2126 * lin[..., 0] + 0.7152 * lin[..., 1] + 0.0722 * lin[..., 2]
    else:
        lum = srgb_to_linear(img / 255.0)
    h, w = lum.shape
    aspect = shape[1] / shape[0]
    if w / h > aspect:
        cw = int(round(h * aspect))
        lum = lum[:, (w - cw) // 2:(w - cw) // 2 + cw]
    else:
        ch = int(round(w / aspect))
        lum = lum[(h - ch) // 2:(h - ch) // 2 + ch, :]
    lum = transform.resize(lum, shape, order=3, anti_aliasing=True, mode="reflect")
    lum = (lum - lum.min()) / max(1e-9, lum.max() - lum.min())
    return lo + (hi - lo) * lum


def soft_rect(shape, y0, y1, x0, x1, soft=0.5):
    """Anti-aliased rectangle coverage (pixel-area exact for axis-aligned edges)."""
    yy = np.arange(shape[0])[:, None] + 0.5
    xx = np.arange(shape[1])[None, :] + 0.5
    fy = np.clip(np.minimum(yy - y0, y1 - yy) + 0.5, 0, 1)
    fx = np.clip(np.minimum(xx - x0, x1 - xx) + 0.5, 0, 1)
    return fy * fx


def soft_disk(shape, cy, cx, r):
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]] + 0.5
    return np.clip(r - np.hypot(yy - cy, xx - cx) + 0.5, 0, 1)


def soft_line(shape, p0, p1, width):
    """Coverage of a straight bar of `width` px from p0 to p1 ((y, x) canvas coordinates)."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]] + 0.5
    p0 = np.asarray(p0, float)
    d = np.asarray(p1, float) - p0
    L = np.hypot(*d)
    t = np.clip(((yy - p0[0]) * d[0] + (xx - p0[1]) * d[1]) / (L * L), 0, 1)
    dist = np.hypot(yy - p0[0] - t * d[0], xx - p0[1] - t * d[1])
    return np.clip(width / 2.0 - dist + 0.5, 0, 1)


class Scene:
    def __init__(self, name, description, layers, **extra):
        self.name = name
        self.description = description
        self.layers = layers  # list of dicts: radiance, alpha, u (arrays on the canvas); optional motion
        self.shake_px = extra.get("shake_px", 0.0)
        self.misregister_px = extra.get("misregister_px", (0.0, 0.0))
        self.moving = extra.get("moving", None)  # (layer index, dy per frame, dx per frame)
        self.photos = extra.get("photos", [])

    def truth(self):
        """Sharp radiance and u of the front-most layer with alpha >= 0.5 (NaN nowhere)."""
        sharp = np.zeros_like(self.layers[0]["alpha"])
        u = np.full_like(sharp, np.nan)
        for L in self.layers:
            sharp = sharp * (1 - L["alpha"]) + L["radiance"] * L["alpha"]
            u = np.where(L["alpha"] >= 0.5, L["u"], u)
        return sharp, u


def _layer(radiance, alpha, u):
    return {"radiance": radiance, "alpha": alpha, "u": u * np.ones_like(alpha)}


def depth_scenes(shape, scene_names=None):
    """The scenes shared by the sweep and the coded pair (canvas `shape`, margins included)."""
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    full = np.ones(shape)
    out = []

    def add(s):
        if scene_names is None or s.name in scene_names:
            out.append(s)

    # 1 slanted plane, 1/z linear in x
    add(Scene("slant-astronaut", "astronaut on a plane slanted in x (near at the left)",
              [_layer(photo("astronaut", shape), full, xx / W)], shake_px=0.5, photos=["astronaut"]))
    # 2 steps
    steps = np.floor(xx / W * 6) / 5
    add(Scene("steps-brick", "brick wall on six fronto-parallel steps (near at the left)",
              [_layer(photo("brick", shape), full, steps)], shake_px=0.7, misregister_px=(0.3, -0.4), photos=["brick"]))
    # 3 curved surface: a dome, nearest at the centre
    r2 = ((yy - H / 2) ** 2 + (xx - W / 2) ** 2) / (0.5 * min(H, W)) ** 2
    add(Scene("dome-coffee", "coffee cup photograph on a curved (paraboloid) surface, nearest at the centre",
              [_layer(photo("coffee", shape), full, np.clip(0.1 + 0.8 * r2, 0, 1))], shake_px=0.3,
              photos=["coffee"]))
    # 4 thin occluders in front of a textured background
    bars = np.zeros(shape)
    for k, x in enumerate(np.linspace(0.2, 0.8, 4)):
        bars = np.maximum(bars, soft_rect(shape, 0, H, x * W - 3 - k, x * W + 3 + k))
    bars = np.maximum(bars, soft_line(shape, (0.15 * H, 0.1 * W), (0.85 * H, 0.9 * W), 5))
    add(Scene("occluder-grass", "thin bars and a diagonal twig (gravel texture, near) over grass (far)",
              [_layer(photo("grass", shape), full, 0.9), _layer(photo("gravel", shape), bars, 0.1)],
              shake_px=1.0, misregister_px=(-0.6, 0.2), photos=["grass", "gravel"]))
    # 5 textureless patch in front of a slanted photograph
    patch = soft_rect(shape, 0.3 * H, 0.7 * H, 0.35 * W, 0.65 * W)
    add(Scene("flat-patch-camera", "cameraman on a slanted plane, a uniform grey card (no texture) in front",
              [_layer(photo("camera", shape), full, 0.4 + 0.6 * yy / H), _layer(0.45 * full, patch, 0.15)],
              shake_px=0.0, photos=["camera"]))
    # 6 highlights near/above saturation on the background, a card in front
    bg = photo("chelsea", shape, 0.02, 0.6)
    rng = np.random.default_rng(6)
    for _ in range(30):
        cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        bg = bg + rng.uniform(0.6, 2.5) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 1.5 ** 2))
    card = soft_rect(shape, 0.55 * H, 0.95 * H, 0.08 * W, 0.55 * W)
    add(Scene("highlights-chelsea", "cat photograph with 30 point highlights up to 2.5× white (saturating), "
              "a coffee card in front", [_layer(bg, full, 0.75), _layer(photo("coffee", shape), card, 0.2)],
              shake_px=0.5, photos=["chelsea", "coffee"]))
    # 7 moving object (sweep: moves 2 px/frame in x; pairs: static)
    obj = soft_disk(shape, 0.45 * H, 0.4 * W, 0.16 * min(H, W))
    add(Scene("moving-rocket", "rocket photograph (far plane) with a round card of text in front that moves "
              "2 px per frame across the sweep", [_layer(photo("rocket", shape), full, 0.85),
                                                   _layer(photo("text", shape), obj, 0.25)],
              shake_px=0.3, moving=(1, 0.0, 2.0), photos=["rocket", "text"]))
    # 8 strong shake on a tilted weak-texture plane with a step
    tilt = np.clip(0.5 * (xx / W + yy / H), 0, 1)
    tilt = np.where(xx > 0.6 * W, np.clip(tilt + 0.25, 0, 1), tilt)
    add(Scene("shake-weak-coffee", "coffee photograph at low contrast (0.25–0.45, weak texture) on a plane tilted "
              "diagonally with a step at 60 % of the width; 1.5 px/frame hand shake",
              [_layer(photo("coffee", shape, 0.25, 0.45), full, tilt)], shake_px=1.5, photos=["coffee"]))
    # 9 staircase of two photographs, thin text card in front
    st = np.floor(yy / H * 4) / 3
    strip = soft_rect(shape, 0.1 * H, 0.9 * H, 0.46 * W, 0.54 * W)
    add(Scene("stairs-gravel", "gravel on four horizontal steps (near at the top), a narrow text strip in front",
              [_layer(photo("gravel", shape), full, st), _layer(photo("text", shape), strip, 0.0)],
              shake_px=1.0, misregister_px=(0.5, 0.5), photos=["gravel", "text"]))
    return out


CARD_PHOTOS = ["astronaut", "coffee", "chelsea", "rocket", "brick", "gravel", "grass", "camera", "coins",
               "immunohistochemistry"]


def cards_scenes(shape, scene_names=None, margin=0):
    """Depth-from-diffusion scenes: cards 0.29 mm thick stacked behind the diffuser (thesis §5); the
    layout is placed on the frame inside `margin`."""
    H, W = shape
    fh, fw = H - 2 * margin, W - 2 * margin
    out = []
    specs = [
        ("cards-L-astronaut", "five cards stacked with L-shaped visible bands (thesis layout)", "L", 5,
         ["astronaut"] * 5, {}),
        ("cards-L-mixed", "five cards, a different photograph on each", "L", 5,
         ["coffee", "chelsea", "rocket", "brick", "gravel"], {}),
        ("cards-strips-grass", "four cards as vertical strips, grass", "strips", 4, ["grass"] * 4, {}),
        ("cards-strips-camera", "six cards as vertical strips, cameraman", "strips", 6, ["camera"] * 6, {}),
        ("cards-L-coins-flat", "five cards, the middle one textureless", "L", 5,
         ["coins", "coins", None, "coins", "coins"], {}),
        ("cards-L-ihc-highlights", "five cards with saturating highlights", "L", 5,
         ["immunohistochemistry"] * 5, {"highlights": 20}),
        ("cards-strips-gravel-shift", "five strips; the diffused frame shifted by (0.3, -0.2) px", "strips", 5,
         ["gravel"] * 5, {"misregister_px": (0.3, -0.2)}),
        ("cards-L-brick-veil", "five cards; the diffuser adds a veil b = 0.02 (reflection)", "L", 5,
         ["brick"] * 5, {"veil": 0.02}),
    ]
    for name, desc, layout, n, photos, extra in specs:
        if scene_names is not None and name not in scene_names:
            continue
        cards = []
        rng = np.random.default_rng(len(out) + 11)
        for k in range(n):  # k = 0: the bottom (deepest) card
            if k == 0:
                alpha = np.ones(shape)
            elif layout == "L":
                f = 0.1 + 0.85 * k / n
                alpha = soft_rect(shape, margin + f * fh, H, margin + f * fw, W)
            else:
                alpha = soft_rect(shape, 0, H, margin + k * fw / n, W)
            p = photos[k]
            if p is None:
                rad = 0.5 * np.ones(shape)
            else:
                rad = photo(p, shape, 0.04, 0.85)
                # each card its own crop of the photograph: shift by a random offset
                rad = np.roll(rad, (rng.integers(0, H), rng.integers(0, W)), axis=(0, 1))
            if extra.get("highlights"):
                yy, xx = np.mgrid[0:H, 0:W] + 0.5
                for _ in range(extra["highlights"] // n + 1):
                    cy, cx = rng.uniform(0, H), rng.uniform(0, W)
                    rad = rad + rng.uniform(0.8, 2.0) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 1.2 ** 2))
            cards.append({"radiance": rad, "alpha": alpha, "card": k})
        out.append({"name": name, "description": desc, "cards": cards, "n": n,
                    "misregister_px": extra.get("misregister_px", (0.0, 0.0)), "veil": extra.get("veil", 0.0),
                    "photos": sorted({p for p in photos if p})})
    return out
