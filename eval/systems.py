"""The camera systems the evaluation renders scenes through (render.py's conventions), and the rig
profiles handed to `psfcam process` so it can turn blur into depth exactly as for a user's files."""

import json
import math
import os

import numpy as np
import render

HERE = os.path.dirname(os.path.abspath(__file__))
APERTURES = os.path.join(HERE, "..", "config", "apertures")

# Focal sweep: the thesis prototype's optics (9 mm f/1.4, 2.2 µm pixels, CoC 2 px), 0.4–2.0 m.
SWEEP = {"f_mm": 9.0, "N": 1.4, "pitch_um": 2.2, "coc_px": 2.0, "z_near_mm": 400.0, "z_far_mm": 2000.0,
         "full_well": 10500.0, "read_e": 3.0, "bits": 12, "white_fill": 0.6, "level_step": 0.5}
# Coded pair / DFD baselines: 50 mm f/8, 10 µm pixels, staircase depths 0.8–1.8 m (thesis §4.4.1).
PAIR = {"f_mm": 50.0, "N": 8.0, "pitch_um": 10.0, "z_near_mm": 800.0, "z_far_mm": 1800.0,
        "full_well": 20000.0, "read_e": 5.0, "bits": 12, "white_fill": 0.8, "level_step": 0.5}
# Depth from diffusion: 50 mm f/1.8, 10 µm pixels, 20° (std) Gaussian diffuser 500 mm away (thesis §5).
DIFFUSION = {"f_mm": 50.0, "N": 1.8, "pitch_um": 10.0, "U_mm": 500.0, "theta_deg": 20.0, "gap_mm": 1.0,
             "step_mm": 0.29, "transmittance": 0.9, "full_well": 20000.0, "read_e": 5.0, "bits": 12,
             "white_fill": 0.8, "level_step": 0.02}


def load_pattern(name):
    if name.startswith("circular"):
        frac = float(name.split(":")[1]) if ":" in name else 1.0
        return render.disk_transmittance(frac)
    with open(os.path.join(APERTURES, name + ".json")) as f:
        return np.asarray(json.load(f)["pattern"], dtype=np.float64)


def throughput(t):
    """Light a pattern passes relative to the open disk inscribed in its frame."""
    return float(np.mean(t)) / (math.pi / 4.0)


def inverse_depth(u, near, far):
    return 1.0 / near + u * (1.0 / far - 1.0 / near)


def _shake_offsets(n, step, rng):
    if step <= 0:
        return np.zeros((n, 2))
    ang = rng.uniform(0, 2 * math.pi, n)
    steps = step * np.stack([np.sin(ang), np.cos(ang)], axis=1)
    steps[0] = 0
    off = np.cumsum(steps, axis=0)
    return off - off[n // 2]


def sweep_plan(cfg=SWEEP):
    lens = render.ThinLens(cfg["f_mm"], cfg["N"], cfg["pitch_um"])
    du = 2.0 * cfg["coc_px"] * lens.p * cfg["N"]  # eq 6.11: δu = 2cN per frame
    s_near, s_far = lens.sensor_distance(cfg["z_near_mm"]), lens.sensor_distance(cfg["z_far_mm"])
    k = int(math.ceil((s_near - s_far) / du)) + 1
    s = s_near - du * np.arange(k)
    return lens, du, s


def render_sweep(scene, margin, rng, cfg=SWEEP):
    """Frames (uint16 DN), per-frame focus distance (m), truth (index, depth m, sharp) in the middle
    frame's geometry, and the shake offsets applied."""
    lens, du, s = sweep_plan(cfg)
    k = len(s)
    shake = _shake_offsets(k, scene.shake_px, rng)
    gain = lens.aperture_mm / lens.p  # blur px per unit of s·(1/f − 1/z) − 1
    layers = [render.Layer(L["radiance"], L["alpha"], inverse_depth(L["u"], cfg["z_near_mm"], cfg["z_far_mm"]))
              for L in scene.layers]
    shifts = [None] * len(layers)
    if scene.moving:
        j, dy, dx = scene.moving
        shifts[j] = [((i - k // 2) * dy, (i - k // 2) * dx) for i in range(k)]
    z_all = 1.0 / np.concatenate([L.param.ravel() for L in layers])
    max_blur = max(np.abs(lens.blur_px(si, z_all)).max() for si in s) + gain * du
    swept = render.SweptDisk(max_blur + 1.0)

    def kernel_fn(si):
        def kernel_of(inv_z):
            b = gain * (si * (1.0 / lens.f - inv_z) - 1.0)
            travel = gain * du * (1.0 / lens.f - inv_z)  # the blur's change while the sensor moves δu
            return swept(b, travel)
        return kernel_of

    step = cfg["level_step"] / (gain * s[0])  # levels ≤ level_step px of blur apart in every frame
    images = render.render_stack(layers, [kernel_fn(si) for si in s], step, shifts)
    frames, signals = [], []
    for i, img in enumerate(images):
        img = render.crop(render.shift_image(img, *shake[i]), margin)
        signals.append(img)
        frames.append(render.sensor(img, rng, cfg["full_well"], cfg["read_e"], cfg["bits"], cfg["white_fill"]))
    sharp, u = scene.truth()
    z = 1.0 / inverse_depth(u, cfg["z_near_mm"], cfg["z_far_mm"])
    index = (s[0] - lens.sensor_distance(z)) / du
    focus_m = [lens.focus_of(si) / 1000.0 for si in s]
    return {"frames": frames, "signals": signals, "focus_m": focus_m, "shake": shake,
            "index": render.crop(index, margin), "depth_m": render.crop(z, margin) / 1000.0,
            "sharp": render.crop(sharp, margin) * cfg["white_fill"]}


def pair_systems(cfg=PAIR):
    """(name, pattern A, pattern B, focus A mm, focus B mm) of the three DFD systems."""
    near, far = cfg["z_near_mm"], cfg["z_far_mm"]
    mid = 1.0 / inverse_depth(0.5, near, far)
    with open(os.path.join(APERTURES, "index.json")) as f:
        pair = json.load(f)["pairs"][0]  # the bank's optimised pair
    a, b = (os.path.splitext(pair[k])[0] for k in ("a", "b"))
    return [("coded %s/%s" % (a, b[-1]) if a[:-1] == b[:-1] else "coded %s/%s" % (a, b), a, b, mid, mid),
            ("circular pair 1.5", "circular", "circular:0.6667", near, near),
            ("two focal planes", "circular", "circular", near, far)]


def render_pair(scene, system, margin, rng, cfg=PAIR):
    name, pa, pb, fa, fb = system
    lens = render.ThinLens(cfg["f_mm"], cfg["N"], cfg["pitch_um"])
    gain = lens.aperture_mm / lens.p
    TA, TB = load_pattern(pa), load_pattern(pb)
    tA, tB = throughput(TA), throughput(TB)
    fill = cfg["white_fill"] / max(tA, tB)  # one exposure for both: the brighter image at white_fill
    sA, sB = lens.sensor_distance(fa), lens.sensor_distance(fb)
    layers = [render.Layer(L["radiance"], L["alpha"], inverse_depth(L["u"], cfg["z_near_mm"], cfg["z_far_mm"]))
              for L in scene.layers]

    def kernel_fn(T, si):
        return lambda inv_z: render.aperture_psf(T, gain * (si * (1.0 / lens.f - inv_z) - 1.0))

    step = cfg["level_step"] / (gain * max(sA, sB))
    imgA, imgB = render.render_stack(layers, [kernel_fn(TA, sA), kernel_fn(TB, sB)], step)
    out = {}
    for tag, img, t, shift in (("A", imgA, tA, (0.0, 0.0)), ("B", imgB, tB, scene.misregister_px)):
        img = render.crop(render.shift_image(img * t, *shift), margin)
        out[tag] = render.sensor(img, rng, cfg["full_well"], cfg["read_e"], cfg["bits"], fill)
    sharp, u = scene.truth()
    z = 1.0 / inverse_depth(u, cfg["z_near_mm"], cfg["z_far_mm"])
    bA = render.crop(lens.blur_px(sA, z), margin)
    brange = (float(np.floor(bA.min() - 2)), float(np.ceil(bA.max() + 2)))
    out.update({"blur": bA, "depth_m": render.crop(z, margin) / 1000.0, "blur_range": brange,
                "sharp": render.crop(sharp, margin) * tA * fill, "focus_a_m": fa / 1000.0, "focus_b_m": fb / 1000.0,
                "patterns": (pa, pb)})
    return out


def pair_rig(cfg=PAIR, width=512, height=512):
    sigma = render.noise_sigma(cfg["full_well"], cfg["read_e"], 0.5)
    return {"name": "eval-pair", "description": "independent evaluation: 50 mm f/8, 10 um pixels",
            "optics": {"focal_length_mm": cfg["f_mm"], "f_number": cfg["N"], "pixel_pitch_um": cfg["pitch_um"],
                       "coc_px": 1.0, "width": width, "height": height, "bit_depth": cfg["bits"]},
            "focus": {"mechanism": "sensor", "lens_sensor_mm_at_zero": 52.0, "mm_per_unit": 1.0},
            "sensor": {"full_well_e": cfg["full_well"], "read_noise_e": cfg["read_e"], "black_level_dn": 0,
                       "bit_depth": cfg["bits"], "noise_calibration": [{"gain_db": 0, "sigma": sigma}]}}


def sweep_rig(cfg=SWEEP, width=512, height=512):
    return {"name": "eval-sweep", "description": "independent evaluation: 9 mm f/1.4, 2.2 um pixels",
            "optics": {"focal_length_mm": cfg["f_mm"], "f_number": cfg["N"], "pixel_pitch_um": cfg["pitch_um"],
                       "coc_px": cfg["coc_px"], "width": width, "height": height, "bit_depth": cfg["bits"]},
            "focus": {"mechanism": "sensor", "lens_sensor_mm_at_zero": 9.2, "mm_per_unit": 1.0},
            "sensor": {"full_well_e": cfg["full_well"], "read_noise_e": cfg["read_e"], "black_level_dn": 0,
                       "bit_depth": cfg["bits"]}}


def card_depths(n, cfg=DIFFUSION):
    """Depth (mm behind the diffuser) of card k, k = 0 the bottom card."""
    return [cfg["gap_mm"] + (n - 1 - k) * cfg["step_mm"] for k in range(n)]


def diffusion_size_px(Z, alpha_tan2, cfg=DIFFUSION):
    """eq 5.3: r = m·Z·tanθ/cos²α with m = V/(Z + U), in px."""
    lens = render.ThinLens(cfg["f_mm"], cfg["N"], cfg["pitch_um"])
    V = lens.sensor_distance(cfg["U_mm"])
    cos2 = 1.0 / (1.0 + alpha_tan2)
    return V / (Z + cfg["U_mm"]) * Z * math.tan(math.radians(cfg["theta_deg"])) / cos2 / lens.p


def render_diffusion(scene, margin, rng, cfg=DIFFUSION):
    lens = render.ThinLens(cfg["f_mm"], cfg["N"], cfg["pitch_um"])
    V = lens.sensor_distance(cfg["U_mm"])  # the lens focused on the diffuser
    cards = scene["cards"]
    depths = card_depths(scene["n"], cfg)
    H, W = cards[0]["alpha"].shape
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    tan2 = ((yy - H / 2) ** 2 + (xx - W / 2) ** 2) * (lens.p / V) ** 2
    tan_t = math.tan(math.radians(cfg["theta_deg"]))
    clear_layers, diff_layers = [], []
    for c, Z in zip(cards, depths):
        b = float(lens.blur_px(V, cfg["U_mm"] + Z))
        clear_layers.append(render.Layer(c["radiance"], c["alpha"], b))
        diff_layers.append(render.Layer(c["radiance"], c["alpha"], diffusion_size_px(Z, tan2, cfg)))
    disk = render.disk_transmittance()

    def lens_psf(Z):
        return render.aperture_psf(disk, float(lens.blur_px(V, cfg["U_mm"] + Z)))

    def diffused_kernel(r):
        rm = r * lens.p
        Z = rm * cfg["U_mm"] / (V * tan_t - rm)  # eq 5.4 on the axis (lens part only)
        return render.convolve_kernels(lens_psf(Z), render.gaussian_kernel(r))

    clear = render.render_layers(clear_layers, lambda b: render.aperture_psf(disk, b), 1.0)
    diff = render.render_layers(diff_layers, diffused_kernel, cfg["level_step"])
    diff = cfg["transmittance"] * diff + scene["veil"]
    diff = render.shift_image(diff, *scene["misregister_px"])
    out = {"clear": render.sensor(render.crop(clear, margin), rng, cfg["full_well"], cfg["read_e"], cfg["bits"],
                                  cfg["white_fill"]),
           "diffused": render.sensor(render.crop(diff, margin), rng, cfg["full_well"], cfg["read_e"], cfg["bits"],
                                     cfg["white_fill"])}
    card_id = np.full((H, W), -1)
    for k, c in enumerate(cards):
        card_id = np.where(c["alpha"] >= 0.5, k, card_id)
    out["card_id"] = render.crop(card_id, margin)
    out["depth_mm"] = np.asarray(depths)[out["card_id"]]
    out["depths"] = depths
    return out


def diffusion_rig(cfg=DIFFUSION, width=512, height=512):
    sigma = render.noise_sigma(cfg["full_well"], cfg["read_e"], 0.5)
    return {"name": "eval-diffusion", "description": "independent evaluation: 50 mm f/1.8, 20 deg diffuser at 500 mm",
            "optics": {"focal_length_mm": cfg["f_mm"], "f_number": cfg["N"], "pixel_pitch_um": cfg["pitch_um"],
                       "coc_px": 1.0, "width": width, "height": height, "bit_depth": cfg["bits"]},
            "focus": {"mechanism": "lens", "lens_sensor_mm_at_zero": 55.0, "mm_per_unit": 1.0},
            "sensor": {"full_well_e": cfg["full_well"], "read_noise_e": cfg["read_e"], "black_level_dn": 0,
                       "bit_depth": cfg["bits"], "noise_calibration": [{"gain_db": 0, "sigma": sigma}]},
            "diffuser": {"profile": "gaussian", "angle_deg": cfg["theta_deg"], "distance_mm": cfg["U_mm"]}}
