"""Appearance of one run: lighting, sky and clouds, cloud/tree shadows, grass colour, wind in leaves.

Teach and every repeat run draw their own `Appearance` from a seed, so the world looks different
from run to run the way a park does between days. `prepare_scene` turns a world and an appearance
into the textures and fields the renderer samples (a few tenths of a second, once per run).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from sims.teach_repeat import textures
from sims.teach_repeat.world import Texture, World

PANORAMA_ELEVATION = (np.radians(45.0), np.radians(-15.0))  # top and bottom rows of the sky
SHADOW_PPM = 8.0  # texels per metre of the shadow field (period 64 m)


@dataclasses.dataclass(frozen=True)
class Appearance:
    """Run-level appearance parameters (all dimensionless unless stated)."""

    gain: float = 1.0  # global exposure multiplier
    gamma: float = 1.0  # tone curve exponent, 255 * gain * (I / 255) ** gamma
    cloud_cover: float = 0.3  # fraction of the sky under cloud, [0, 1]
    cloud_seed: int = 0
    grass_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # BGR multipliers of the lawn
    shadow_strength: float = 0.0  # light lost in shadow, [0, 0.8]
    shadow_cover: float = 0.4  # fraction of the ground in shadow, [0, 1]
    shadow_seed: int = 0
    sun_azimuth: float = 0.0  # radians; shadows shift by height along it
    wind_px: float = 0.0  # displacement of foliage texels by wind, texels
    wind_seed: int = 0
    noise_sigma: float = 2.0  # sensor noise, grey levels
    visibility: float = 150.0  # metres; contrast falls as exp(-depth / visibility) (aerial perspective)

    def __post_init__(self):
        checks = {"gain": (0.2, 3.0), "gamma": (0.3, 3.0), "cloud_cover": (0.0, 1.0),
                  "shadow_strength": (0.0, 0.8), "shadow_cover": (0.0, 1.0),
                  "wind_px": (0.0, 20.0), "noise_sigma": (0.0, 30.0), "visibility": (10.0, 1e6)}
        for name, (lo, hi) in checks.items():
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"Appearance.{name} must lie in [{lo}, {hi}], got {value}")


def sample_appearance(rng: np.random.Generator, variability: float = 1.0) -> Appearance:
    """A random appearance; `variability` in [0, 2] scales how far it strays from a mild day."""
    if not 0.0 <= variability <= 2.0:
        raise ValueError(f"variability must lie in [0, 2], got {variability}")
    v = variability
    seeds = rng.integers(0, 2**31, 3)
    return Appearance(
        gain=float(np.exp(v * rng.uniform(-0.2, 0.2))),
        gamma=float(np.exp(v * rng.uniform(-0.12, 0.12))),
        cloud_cover=float(np.clip(rng.uniform(0.05, 0.35 + 0.3 * v), 0, 1)),
        cloud_seed=int(seeds[0]),
        grass_tint=tuple(float(t) for t in 1.0 + v * rng.uniform(-0.15, 0.15, 3)),
        shadow_strength=float(np.clip(v * rng.uniform(0.0, 0.2), 0, 0.8)),
        shadow_cover=float(rng.uniform(0.2, 0.6)),
        shadow_seed=int(seeds[1]),
        sun_azimuth=float(rng.uniform(0, 2 * np.pi)),
        wind_px=float(v * rng.uniform(2.0, 6.0)),
        wind_seed=int(seeds[2]),
        noise_sigma=float(rng.uniform(1.5, 3.0)),
        visibility=float(rng.uniform(100.0, 200.0) / v if v > 0 else 150.0),
    )


@dataclasses.dataclass
class Scene:
    """A world as seen under one appearance: what the renderer samples."""

    world: World
    appearance: Appearance
    textures: dict[str, Texture]  # world textures, foliage moved by the wind
    grass: tuple[np.ndarray, ...]  # mip levels of the tinted lawn tile, (S / 2**l, S / 2**l, 3) uint8
    sky: np.ndarray  # (Hp, Wp, 3) uint8 cylindrical panorama, rows span PANORAMA_ELEVATION
    shadow: np.ndarray  # (Sh, Sh) float32 light factor in [1 - shadow_strength, 1], periodic
    _noise: dict = dataclasses.field(default_factory=dict)

    def noise_bank(self, shape: tuple[int, int, int]) -> np.ndarray:
        """Sensor noise, int16 `(2H, 2W, 3)`, from which each frame crops a random window."""
        if shape not in self._noise:
            rng = np.random.default_rng(self.appearance.cloud_seed + 7)
            big = (2 * shape[0], 2 * shape[1], shape[2])
            self._noise[shape] = np.round(self.appearance.noise_sigma * rng.standard_normal(big)).astype(np.int16)
        return self._noise[shape]


def prepare_scene(world: World, appearance: Appearance) -> Scene:
    """Builds the appearance-dependent textures and fields of a run."""
    tint = np.asarray(appearance.grass_tint, np.float32)
    wind_rng = np.random.default_rng(appearance.wind_seed)
    blades = textures.grass_blades(wind_rng, world.grass)
    grass = np.clip(blades.astype(np.float32) * tint, 0, 255).astype(np.uint8)
    levels = [grass]
    while len(levels) < 6:
        levels.append(cv2.pyrDown(levels[-1]))
    moved = dict(world.textures)
    for key in world.foliage:
        moved[key] = _blow(world.textures[key], appearance.wind_px, wind_rng)
    return Scene(world, appearance, moved, tuple(levels), _sky(world, appearance), _shadow(appearance))


def _blow(texture: Texture, amplitude: float, rng: np.random.Generator) -> Texture:
    """Moves leaves by a smooth random displacement of about `amplitude` texels."""
    base = texture.levels[0]
    if amplitude <= 0:
        return texture
    h, w = base.shape[:2]
    dx = (textures.fractal_noise(rng, (h, w), octaves=3, base_cells=max(2, w // 12)) - 0.5) * 2 * amplitude
    dy = (textures.fractal_noise(rng, (h, w), octaves=3, base_cells=max(2, w // 12)) - 0.5) * 2 * amplitude
    xx, yy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    blown = cv2.remap(base, xx + dx, yy + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return Texture.build(np.ascontiguousarray(blown[..., :3]), blown[..., 3] / 255.0, len(texture.levels))


def panorama_shape(width: int) -> tuple[int, int, int]:
    """(rows, cols, horizon row) of a panorama `width` columns wide covering 360 degrees."""
    top, bottom = PANORAMA_ELEVATION
    rows = int(round((top - bottom) / (2 * np.pi) * width))
    return rows, width, int(round(top / (top - bottom) * rows))


def _sky(world: World, appearance: Appearance) -> np.ndarray:
    width = world.treeline.shape[0]
    rows, _, horizon = panorama_shape(width)
    rng = np.random.default_rng(appearance.cloud_seed)
    return textures.sky_panorama(rng, width, rows, horizon_row=horizon,
                                 cloud_cover=appearance.cloud_cover, treeline=world.treeline)


def _shadow(appearance: Appearance, size: int = 512) -> np.ndarray:
    rng = np.random.default_rng(appearance.shadow_seed)
    field = textures.fractal_noise(rng, (size, size), octaves=5, base_cells=6, periodic=True)
    thresh = np.quantile(field, appearance.shadow_cover)
    shade = np.clip((thresh - field) / 0.08, 0, 1)  # 1 in shadow, soft penumbra
    return (1.0 - appearance.shadow_strength * shade).astype(np.float32)
