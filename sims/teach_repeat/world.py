"""Planar textured surfaces of the rendered park and the builders of its objects.

A world is a lawn (one tileable ground plane), a sky panorama at infinity and a list of textured
quads: building facades, tree trunks and canopy billboards, hedges, walls, benches and posts. Large
quads are cut into panels of a few metres so that each panel picks its own mip level when rendered.
Coordinates follow `routes.py`: x east, y north, z up, metres.
"""

from __future__ import annotations

import dataclasses
import hashlib

import cv2
import numpy as np

from sims.teach_repeat import textures

KINDS = ("ground", "sky", "facade", "foliage", "bark", "bench", "wall", "metal")
KIND = {name: i for i, name in enumerate(KINDS)}


@dataclasses.dataclass(frozen=True)
class Texture:
    """Mip pyramid of a BGRA texture; level 0 has `ppm` texels per metre."""

    levels: tuple[np.ndarray, ...]  # level l: (H / 2**l, W / 2**l, 4) uint8, alpha 255 = opaque

    @staticmethod
    def build(bgr: np.ndarray, alpha: np.ndarray | None = None, n_levels: int = 6) -> "Texture":
        if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
            raise ValueError(f"texture must be (H, W, 3) uint8, got {bgr.shape} {bgr.dtype}")
        a = np.full(bgr.shape[:2], 255, np.uint8) if alpha is None else (alpha * 255).astype(np.uint8)
        levels = [np.dstack([bgr, a])]
        while len(levels) < n_levels and min(levels[-1].shape[:2]) >= 8:
            levels.append(cv2.pyrDown(levels[-1]))
        return Texture(tuple(levels))


@dataclasses.dataclass(frozen=True)
class Surface:
    """A planar quad: world point `origin + a * u_axis + b * v_axis` for (a, b) in [0, 1]^2 shows
    texel `(u0 + a (u1 - u0), v0 + b (v1 - v0))` of level 0 of texture `texture`."""

    origin: np.ndarray  # (3,) metres
    u_axis: np.ndarray  # (3,) metres, along texture columns
    v_axis: np.ndarray  # (3,) metres, along texture rows
    texture: str
    rect: tuple[float, float, float, float]  # (u0, v0, u1, v1) level-0 texels
    kind: int

    @property
    def corners(self) -> np.ndarray:
        o, u, v = self.origin, self.u_axis, self.v_axis
        return np.stack([o, o + u, o + u + v, o + v])


@dataclasses.dataclass
class World:
    """Everything static: textures by name, quads, the lawn tile and the far treeline."""

    seed: int
    textures: dict[str, Texture] = dataclasses.field(default_factory=dict)
    surfaces: list[Surface] = dataclasses.field(default_factory=list)
    foliage: list[str] = dataclasses.field(default_factory=list)  # textures that wind moves
    grass: np.ndarray | None = None  # (S, S, 3) uint8 tileable lawn
    grass_ppm: float = 32.0
    patches: np.ndarray | None = None  # (P, P) float32 tileable brightness of the lawn
    patches_ppm: float = 2.0
    treeline: np.ndarray | None = None  # (W_pano,) rows of distant trees above the horizon

    def add_texture(self, key: str, bgr: np.ndarray, alpha: np.ndarray | None = None,
                    foliage: bool = False) -> str:
        self.textures[key] = Texture.build(bgr, alpha)
        if foliage:
            self.foliage.append(key)
        return key

    def add_quad(self, origin, u_axis, v_axis, key: str, kind: str, panel_m: float = 3.0) -> None:
        """Adds a textured quad covering all of texture `key`, cut into panels <= `panel_m`."""
        origin, u_axis, v_axis = (np.asarray(a, np.float64) for a in (origin, u_axis, v_axis))
        h, w = self.textures[key].levels[0].shape[:2]
        nu = max(1, int(np.ceil(np.linalg.norm(u_axis) / panel_m)))
        nv = max(1, int(np.ceil(np.linalg.norm(v_axis) / panel_m)))
        for i in range(nu):
            for j in range(nv):
                o = origin + (i / nu) * u_axis + (j / nv) * v_axis
                rect = (w * i / nu, h * j / nv, w * (i + 1) / nu, h * (j + 1) / nv)
                self.surfaces.append(Surface(o, u_axis / nu, v_axis / nv, key, rect, KIND[kind]))

    def fingerprint(self) -> str:
        """A short hash of the world's geometry and textures, for keying caches of its renders.

        Hashes every quad and a subsampled copy of every texture, the lawn and the treeline, so an
        edit of the layout code changes the key even when no version number was bumped.
        """
        h = hashlib.sha1()
        if self.surfaces:
            c = self.compiled()
            for a in (c.origin, c.u_axis, c.v_axis, c.rect, c.kind):
                h.update(np.ascontiguousarray(a).tobytes())
        for key in sorted(self.textures):
            h.update(key.encode())
            h.update(np.ascontiguousarray(self.textures[key].levels[0][::5, ::5]).tobytes())
        for a in (self.grass, self.patches, self.treeline):
            if a is not None:
                h.update(np.ascontiguousarray(a).tobytes())
        h.update(",".join(sorted(self.foliage)).encode())
        return h.hexdigest()[:16]

    def compiled(self) -> "CompiledSurfaces":
        """Arrays of all quads for the renderer, rebuilt when surfaces were added."""
        cache = getattr(self, "_compiled", None)
        if cache is None or len(cache.kind) != len(self.surfaces):
            cache = CompiledSurfaces.build(self.surfaces)
            self._compiled = cache
        return cache


@dataclasses.dataclass(frozen=True)
class CompiledSurfaces:
    """The quads of a world as stacked arrays (N quads)."""

    origin: np.ndarray  # (N, 3)
    u_axis: np.ndarray  # (N, 3)
    v_axis: np.ndarray  # (N, 3)
    rect: np.ndarray  # (N, 4) level-0 texels (u0, v0, u1, v1)
    kind: np.ndarray  # (N,) int
    texture: tuple[str, ...]  # (N,)
    centre: np.ndarray  # (N, 3)
    radius: np.ndarray  # (N,)
    area: np.ndarray  # (N,) square metres

    @staticmethod
    def build(surfaces: list[Surface]) -> "CompiledSurfaces":
        o = np.stack([s.origin for s in surfaces])
        u = np.stack([s.u_axis for s in surfaces])
        v = np.stack([s.v_axis for s in surfaces])
        centre = o + 0.5 * (u + v)
        radius = 0.5 * np.maximum(np.linalg.norm(u + v, axis=1), np.linalg.norm(u - v, axis=1))
        return CompiledSurfaces(o, u, v, np.array([s.rect for s in surfaces], np.float64),
                                np.array([s.kind for s in surfaces]), tuple(s.texture for s in surfaces),
                                centre, radius, np.linalg.norm(np.cross(u, v), axis=1))

    @property
    def corners(self) -> np.ndarray:
        """(N, 4, 3) corners in texture order (0,0), (1,0), (1,1), (0,1)."""
        o, u, v = self.origin, self.u_axis, self.v_axis
        return np.stack([o, o + u, o + u + v, o + v], 1)


def _up() -> np.ndarray:
    return np.array([0.0, 0.0, 1.0])


def _dir(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw), 0.0])


def add_building(world: World, rng: np.random.Generator, centre, size, yaw: float, height: float,
                 *, style: int, ppm: float = 40.0, windows: float = 1.0) -> None:
    """A box building: four outward facades of `size = (width along yaw, depth)` metres."""
    c = np.array([centre[0], centre[1], 0.0])
    ax, ay = _dir(yaw) * size[0] / 2, _dir(yaw + np.pi / 2) * size[1] / 2
    # corners counter-clockwise seen from above; each wall runs from p to q with the building on its left
    ring = [c - ax - ay, c + ax - ay, c + ax + ay, c - ax + ay]
    for k in range(4):
        p, q = ring[k], ring[(k + 1) % 4]
        width = float(np.linalg.norm(q - p))
        key = world.add_texture(f"facade{len(world.textures)}",
                                textures.facade(rng, width, height, ppm=ppm, style=style, window_density=windows))
        world.add_quad(p + height * _up(), q - p, -height * _up(), key, "facade")


def add_tree(world: World, rng: np.random.Generator, xy, *, height: float, canopy: float,
             ppm: float = 40.0, panel_m: float = 2.5) -> None:
    """A tree: crossed bark quads for the trunk and crossed leafy billboards for the canopy."""
    base = np.array([xy[0], xy[1], 0.0])
    trunk_h = height - 0.8 * canopy
    bark = world.add_texture(f"bark{len(world.textures)}",
                             textures.bark(rng, max(8, round(0.4 * ppm)), max(8, round(trunk_h * ppm))))
    leaf_bgr, leaf_a = textures.leaves(rng, round(canopy * ppm), round(canopy * ppm))
    leaf = world.add_texture(f"leaves{len(world.textures)}", leaf_bgr, leaf_a, foliage=True)
    yaw0 = rng.uniform(0, np.pi)
    for yaw in (yaw0, yaw0 + np.pi / 2):
        d = _dir(yaw)
        world.add_quad(base - 0.2 * d + trunk_h * _up(), 0.4 * d, -trunk_h * _up(), bark, "bark")
        top = base + (height) * _up() - canopy / 2 * d
        world.add_quad(top, canopy * d, -canopy * _up(), leaf, "foliage", panel_m=panel_m)


def add_hedge(world: World, rng: np.random.Generator, start, end, *, height: float,
              ppm: float = 40.0) -> None:
    """A straight hedge from `start` to `end` (x, y), its face textured on both sides."""
    p, q = np.array([*start, 0.0]), np.array([*end, 0.0])
    length = float(np.linalg.norm(q - p))
    bgr, alpha = textures.leaves(rng, round(length * ppm), round(height * ppm), density=1.3,
                                 round_canopy=False)
    key = world.add_texture(f"hedge{len(world.textures)}", bgr, alpha, foliage=True)
    world.add_quad(p + height * _up(), q - p, -height * _up(), key, "foliage")


def add_wall(world: World, rng: np.random.Generator, start, end, *, height: float,
             ppm: float = 40.0) -> None:
    """A low stone wall from `start` to `end` (x, y)."""
    p, q = np.array([*start, 0.0]), np.array([*end, 0.0])
    length = float(np.linalg.norm(q - p))
    key = world.add_texture(f"wall{len(world.textures)}",
                            textures.stone_wall(rng, round(length * ppm), round(height * ppm), ppm))
    world.add_quad(p + height * _up(), q - p, -height * _up(), key, "wall")


def add_bench(world: World, rng: np.random.Generator, xy, yaw: float, *, ppm: float = 60.0) -> None:
    """A park bench facing direction `yaw`: slatted seat and backrest on dark metal legs."""
    length, depth = 1.8, 0.45
    d, n = _dir(yaw - np.pi / 2), _dir(yaw)  # along the bench, towards the sitter's front
    c = np.array([xy[0], xy[1], 0.0])
    back_bgr, back_a = textures.wood_slats(rng, round(length * ppm), round(0.45 * ppm), 3)
    seat_bgr, seat_a = textures.wood_slats(rng, round(length * ppm), round(depth * ppm), 4, gap=0.2)
    back = world.add_texture(f"bench{len(world.textures)}", back_bgr, back_a)
    seat = world.add_texture(f"bench{len(world.textures)}", seat_bgr, seat_a)
    left = c - length / 2 * d
    world.add_quad(left - 0.05 * n + 0.95 * _up(), length * d, -0.45 * _up() + 0.06 * n, back, "bench")
    world.add_quad(left + 0.45 * _up(), length * d, depth * n, seat, "bench")
    metal = _metal(world)
    for t in (0.1, length - 0.15):
        world.add_quad(left + t * d + 0.45 * _up(), 0.05 * d, -0.45 * _up(), metal, "metal")
        world.add_quad(left + t * d + depth * n + 0.45 * _up(), 0.05 * d, -0.45 * _up(), metal, "metal")


def add_post(world: World, xy, *, height: float = 3.5) -> None:
    """A lamp post or sign post: a thin dark quad."""
    base = np.array([xy[0], xy[1], 0.0])
    world.add_quad(base - 0.06 * _dir(0.7) + height * _up(), 0.12 * _dir(0.7), -height * _up(),
                   _metal(world), "metal")


def _metal(world: World) -> str:
    if "metal" not in world.textures:
        world.add_texture("metal", np.full((8, 8, 3), 38, np.uint8))
    return "metal"
