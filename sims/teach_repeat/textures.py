"""Procedural textures of the teach-and-repeat park: grass, bark, leaves, facades, bench slats, sky.

Every generator takes a `numpy.random.Generator` and returns BGR uint8 `(H, W, 3)` (plus an alpha
`(H, W)` float32 in [0, 1] where the surface has holes), so the whole world follows from one seed.
What matters for the experiment is contrast at the scale a corner detector sees: grass is soft and
low in contrast, clouds are soft-edged, bark and leaves are busy but self-similar, and facades carry
sharp, distinctive structure (window frames, signs, drainpipes).
"""

from __future__ import annotations

import string

import cv2
import numpy as np


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], *, octaves: int = 5,
                  base_cells: int = 4, persistence: float = 0.55, periodic: bool = False) -> np.ndarray:
    """Multi-octave value noise in [0, 1], `(H, W)` float32.

    Octave `o` interpolates a random grid of `base_cells * 2**o` cells (bicubic) and is weighted by
    `persistence**o`. With `periodic=True` the result tiles seamlessly (the grid is wrap-padded).
    """
    h, w = shape
    if h < 2 or w < 2 or octaves < 1 or base_cells < 1:
        raise ValueError(f"fractal_noise needs shape >= (2, 2), octaves >= 1 and base_cells >= 1; "
                         f"got shape={shape}, octaves={octaves}, base_cells={base_cells}")
    out = np.zeros((h, w), np.float32)
    for o in range(octaves):
        cells = base_cells * 2**o
        gh, gw = max(1, round(cells * h / max(h, w))), max(1, round(cells * w / max(h, w)))
        out += persistence**o * _value_layer(rng.random((gh, gw), dtype=np.float32), h, w, periodic)
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def _value_layer(grid: np.ndarray, h: int, w: int, periodic: bool) -> np.ndarray:
    gh, gw = grid.shape
    if not periodic:
        return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    pad = 2
    big = np.pad(grid, pad, mode="wrap")
    sy, sx = h / gh, w / gw
    layer = cv2.resize(big, (round(big.shape[1] * sx), round(big.shape[0] * sy)),
                       interpolation=cv2.INTER_CUBIC)
    y0, x0 = round(pad * sy), round(pad * sx)
    return np.ascontiguousarray(layer[y0:y0 + h, x0:x0 + w])


def _colourise(value: np.ndarray, dark_bgr, light_bgr) -> np.ndarray:
    dark, light = np.asarray(dark_bgr, np.float32), np.asarray(light_bgr, np.float32)
    return np.clip(dark + value[..., None] * (light - dark), 0, 255).astype(np.uint8)


def grass(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Tileable lawn colour: soft multi-octave variation only (the blades come per run)."""
    tone = 0.6 * fractal_noise(rng, (size, size), octaves=4, base_cells=2, periodic=True)
    tone += 0.4 * fractal_noise(rng, (size, size), octaves=3, base_cells=16, periodic=True)
    return _colourise(tone, (38, 96, 58), (62, 138, 92))


def grass_blades(rng: np.random.Generator, lawn: np.ndarray, *, contrast: int = 10) -> np.ndarray:
    """Faint blade strokes (+-`contrast` grey levels) over a lawn tile, wrapping at its edges.

    Blades move and grow from day to day, so each run draws its own: fine lawn texture is never a
    stable landmark, as on a real lawn.
    """
    size, pad = lawn.shape[0], 8
    layer = np.zeros((size + 2 * pad, size + 2 * pad), np.int16)
    for _ in range(size * size // 40):
        x, y = (int(v) for v in rng.integers(pad, size + pad, 2))
        dx, dy = int(rng.integers(-2, 3)), int(rng.integers(-6, -1))
        cv2.line(layer, (x, y), (x + dx, y + dy), int(rng.integers(-contrast, contrast + 1)), 1)
    wrap = (np.arange(size + 2 * pad) - pad) % size
    strokes = np.zeros((size, size), np.int32)
    np.add.at(strokes, (wrap[:, None], wrap[None, :]), layer)
    img = np.clip(lawn.astype(np.int32) + strokes[..., None], 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(img, (3, 3), 0.7, borderType=cv2.BORDER_WRAP)


def ground_patches(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Tileable large-scale brightness of the lawn in [0.8, 1.15] (worn and lush patches), float32."""
    return (0.8 + 0.35 * fractal_noise(rng, (size, size), octaves=3, base_cells=3,
                                       periodic=True)).astype(np.float32)


def bark(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Trunk bark: vertical streaks and dark fissures."""
    streak = fractal_noise(rng, (h, max(2, w // 6)), octaves=4, base_cells=6)
    streak = cv2.resize(streak, (w, h), interpolation=cv2.INTER_CUBIC)
    fine = fractal_noise(rng, (h, w), octaves=3, base_cells=12)
    value = np.clip(0.65 * streak + 0.35 * fine, 0, 1)
    value = np.where(value < 0.3, value * 0.4, value)
    return _colourise(value, (22, 32, 45), (82, 104, 128))


def leaves(rng: np.random.Generator, w: int, h: int, *, density: float = 1.0,
           round_canopy: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Foliage of a canopy or hedge: overlapping leaf blobs on a dark base, with a ragged outline.

    Returns (bgr, alpha). `round_canopy` gives an ellipse with noisy edges (tree), otherwise a
    rectangle with a ragged top (hedge).
    """
    base = _colourise(fractal_noise(rng, (h, w), octaves=4, base_cells=4), (18, 48, 22), (40, 90, 52))
    img = base.copy()
    hue = rng.uniform(-1, 1)
    for _ in range(int(density * w * h / 35)):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        ax, ay = int(rng.integers(2, 6)), int(rng.integers(1, 4))
        g = int(rng.integers(60, 170))
        colour = (int(g * rng.uniform(0.25, 0.5)), g, int(g * (0.45 + 0.15 * hue + rng.uniform(0, 0.3))))
        cv2.ellipse(img, (cx, cy), (ax, ay), float(rng.uniform(0, 180)), 0, 360, colour, -1)
    edge = fractal_noise(rng, (h, w), octaves=4, base_cells=5)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if round_canopy:
        r = np.hypot((xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2))
        alpha = (r + 0.35 * (edge - 0.5) < 0.85).astype(np.float32)
    else:
        top = (0.08 + 0.12 * edge[0]) * h
        alpha = (yy > top[None, :] + 0.05 * h * (edge - 0.5)).astype(np.float32)
    return img, alpha


def _brick_wall(rng: np.random.Generator, w: int, h: int, ppm: float, palette) -> np.ndarray:
    mortar = np.array(palette[1], np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = mortar
    bh, bw = max(2, round(0.075 * ppm)), max(4, round(0.23 * ppm))
    brick = np.array(palette[0], np.float32)
    for row, y in enumerate(range(0, h, bh)):
        shift = (row % 2) * bw // 2
        for x in range(-shift, w, bw):
            c = brick * rng.uniform(0.75, 1.2)
            img[y:y + bh - 1, max(x, 0):max(x + bw - 1, 0)] = c
    grain = fractal_noise(rng, (h, w), octaves=3, base_cells=24)
    return np.clip(img * (0.85 + 0.3 * grain[..., None]), 0, 255).astype(np.uint8)


_WALLS = [((52, 70, 150), (170, 180, 185)),    # red brick, pale mortar
          ((120, 175, 205), (150, 180, 190)),  # yellow Cotswold stone
          ((196, 204, 208), (196, 204, 208))]  # white render (no bricks)


def facade(rng: np.random.Generator, width_m: float, height_m: float, *, ppm: float = 40.0,
           style: int = 0, window_density: float = 1.0) -> np.ndarray:
    """Building facade: wall (brick, stone or render), windows on each floor, a door, pipes, signs."""
    w, h = max(8, round(width_m * ppm)), max(8, round(height_m * ppm))
    style %= len(_WALLS)
    if style == 2:
        tone = fractal_noise(rng, (h, w), octaves=4, base_cells=4)
        img = _colourise(tone, (178, 186, 190), (214, 220, 224))
    else:
        img = _brick_wall(rng, w, h, ppm, _WALLS[style])
    floors = max(1, int(height_m // 3.2))
    n_win = max(1, int(width_m / 2.4 * window_density))
    pitch = width_m / n_win
    for f in range(floors):
        for k in range(n_win):
            if rng.random() < 0.12:
                continue
            x0 = round((k * pitch + 0.35 * pitch) * ppm)
            y0 = round((height_m - (f + 1) * 3.2 + 0.9) * ppm)
            _window(rng, img, x0, y0, round(0.3 * pitch * ppm + 0.4 * ppm), round(1.5 * ppm), ppm)
    door_x = round(rng.uniform(0.1, 0.8) * (w - ppm))
    cv2.rectangle(img, (door_x, h - round(2.2 * ppm)), (door_x + round(1.1 * ppm), h - 1),
                  tuple(int(v) for v in rng.integers(20, 120, 3)), -1)
    for _ in range(int(width_m // 8) + 1):
        x = int(rng.integers(0, w))
        cv2.line(img, (x, 0), (x, h), (60, 60, 60), max(1, round(0.08 * ppm)))
    if rng.random() < 0.8:
        _sign(rng, img, ppm)
    return img


def _window(rng, img, x0, y0, ww, wh, ppm) -> None:
    frame = (235, 235, 235) if rng.random() < 0.7 else (40, 40, 40)
    t = max(1, round(0.06 * ppm))
    cv2.rectangle(img, (x0 - t, y0 - t), (x0 + ww + t, y0 + wh + t), frame, -1)
    glass = fractal_noise(rng, (max(wh, 2), max(ww, 2)), octaves=2, base_cells=2)
    pane = _colourise(glass, (45, 35, 30), (140, 120, 100))
    if rng.random() < 0.35:  # curtains or blinds
        pane[:, : ww // 3] = tuple(int(v) for v in rng.integers(60, 220, 3))
    h, w = img.shape[:2]
    ys, xs = slice(max(y0, 0), min(y0 + wh, h)), slice(max(x0, 0), min(x0 + ww, w))
    img[ys, xs] = pane[: ys.stop - ys.start, : xs.stop - xs.start]
    cv2.line(img, (x0 + ww // 2, y0), (x0 + ww // 2, y0 + wh), frame, t)
    cv2.line(img, (x0, y0 + wh // 2), (x0 + ww, y0 + wh // 2), frame, t)
    cv2.rectangle(img, (x0 - 2 * t, y0 + wh + t), (x0 + ww + 2 * t, y0 + wh + 3 * t), (200, 205, 210), -1)


def _sign(rng, img, ppm) -> None:
    h, w = img.shape[:2]
    sw, sh = round(rng.uniform(1.5, 3.5) * ppm), round(0.5 * ppm)
    x0, y0 = int(rng.integers(0, max(1, w - sw))), round(2.5 * ppm)
    bg = tuple(int(v) for v in rng.integers(0, 255, 3))
    cv2.rectangle(img, (x0, h - y0 - sh), (x0 + sw, h - y0), bg, -1)
    text = "".join(rng.choice(list(string.ascii_uppercase), size=int(rng.integers(4, 9))))
    ink = tuple(255 - v for v in bg)
    cv2.putText(img, text, (x0 + 4, h - y0 - sh // 4), cv2.FONT_HERSHEY_SIMPLEX,
                sh / 40.0, ink, max(1, sh // 12), cv2.LINE_AA)


def wood_slats(rng: np.random.Generator, w: int, h: int, n_slats: int, *,
               gap: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    """Bench seat or backrest: horizontal planks with wood grain, see-through gaps between them."""
    grain = fractal_noise(rng, (max(2, h // 4), w), octaves=4, base_cells=8)
    grain = cv2.resize(grain, (w, h), interpolation=cv2.INTER_CUBIC)
    img = _colourise(grain, (30, 60, 95), (85, 130, 175))
    alpha = np.ones((h, w), np.float32)
    pitch = h / n_slats
    for k in range(n_slats):
        y1 = round((k + 1) * pitch)
        alpha[max(0, round(y1 - gap * pitch)):y1] = 0.0
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (25, 30, 35), max(1, w // 60))
    return img, alpha


def stone_wall(rng: np.random.Generator, w: int, h: int, ppm: float) -> np.ndarray:
    """Low dry-stone wall: irregular grey stones with dark joints."""
    img = np.full((h, w, 3), 70, np.uint8)
    for _ in range(int(w * h / (0.04 * ppm * ppm))):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        ax, ay = round(rng.uniform(0.08, 0.2) * ppm), round(rng.uniform(0.05, 0.12) * ppm)
        g = int(rng.integers(110, 200))
        cv2.ellipse(img, (cx, cy), (ax, ay), 0, 0, 360, (g - 10, g, g + 5), -1)
    return img


def sky_panorama(rng: np.random.Generator, width: int, height: int, *, horizon_row: int,
                 cloud_cover: float, treeline: np.ndarray | None = None) -> np.ndarray:
    """Cylindrical sky (azimuth across, elevation down) with soft clouds and an optional treeline.

    `cloud_cover` in [0, 1] sets the fraction of sky under cloud; `treeline` (width,) gives the
    height in rows of a distant tree silhouette above `horizon_row`.
    """
    if not 0.0 <= cloud_cover <= 1.0:
        raise ValueError(f"cloud_cover must lie in [0, 1], got {cloud_cover}")
    rows = np.arange(height, dtype=np.float32)[:, None]
    t = np.clip(1.0 - rows / max(horizon_row, 1), 0, 1)
    blue = np.stack([235 - 40 * t, 200 - 70 * t, 185 - 110 * t], -1) * np.ones((1, width, 1))
    cloud = fractal_noise(rng, (height, width), octaves=6, base_cells=6, periodic=True)
    thresh = np.quantile(cloud[: horizon_row], 1.0 - cloud_cover) if cloud_cover > 0 else 2.0
    cover = np.clip((cloud - thresh) / 0.12, 0, 1)[..., None]
    shade = 150 + 105 * fractal_noise(rng, (height, width), octaves=5, base_cells=10, periodic=True)
    img = blue * (1 - cover) + shade[..., None] * cover
    img[horizon_row:] = (95, 120, 105)  # hazy far lawn below the horizon
    if treeline is not None:
        top = horizon_row - treeline.astype(np.int64)
        mask = rows >= top[None, :]
        far = _colourise(fractal_noise(rng, (height, width), octaves=4, base_cells=40), (50, 70, 55), (85, 110, 95))
        img = np.where(mask[..., None] & (rows < horizon_row)[..., None], far, img)
    return np.clip(img, 0, 255).astype(np.uint8)
