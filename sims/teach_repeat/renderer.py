"""Pinhole-camera renderer of the park with a z-buffer, built from OpenCV homography warps.

Each planar surface (the lawn and every quad) maps to the image by a homography
`H = K [R u', R v', R (o' - C)]` from its texels; `cv2.warpPerspective` draws it inside the projection
of the surface clipped to the near plane, and its exact per-pixel depth `z = n.(R(o - C)) / n.K^-1 p`
decides visibility against a z-buffer. The sky is a panorama at infinity (depth `inf`, as a stereo
camera cannot range it). Shadows are a world-anchored light field applied through the depth map,
distant surfaces fade into the haze (aerial perspective, `Appearance.visibility`), then exposure,
gamma and sensor noise give the final 8-bit image.

Camera frame (OpenCV): x right, y down, z forward; poses are planar `(x, y, yaw)` in the world
frame of `routes.py`, the camera `mount_height` metres above the lawn and pitched down by `pitch`.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from sims.teach_repeat.appearance import PANORAMA_ELEVATION, SHADOW_PPM, Scene
from sims.teach_repeat.world import KIND

NEAR = 0.05  # metres
MAX_RANGE = 150.0  # metres; the lawn beyond this is the haze of the panorama
HAZE = np.array([235.0, 205.0, 185.0], np.float32)  # BGR colour distant surfaces fade into


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole camera at robot height (a Bumblebee-like 65 degree field of view by default)."""

    width: int = 640
    height: int = 480
    focal: float = 500.0  # pixels
    mount_height: float = 0.75  # metres above the ground
    pitch: float = 0.087  # radians, down positive

    def __post_init__(self):
        if self.width < 16 or self.height < 16 or not self.focal > 0:
            raise ValueError(f"Camera needs width, height >= 16 and focal > 0, got {self}")
        if not 0 < self.mount_height < 10 or not -0.5 < self.pitch < 0.5:
            raise ValueError(f"Camera mount_height must lie in (0, 10) m and pitch in (-0.5, 0.5) rad, got {self}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.focal, 0, (self.width - 1) / 2],
                         [0, self.focal, (self.height - 1) / 2], [0, 0, 1.0]])

    def rotation(self, yaw: float) -> np.ndarray:
        """World-to-camera rotation `(3, 3)`: its rows are the camera axes in the world frame."""
        c, s, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(self.pitch), np.sin(self.pitch)
        fwd, right, down = np.array([c, s, 0.0]), np.array([s, -c, 0.0]), np.array([0, 0, -1.0])
        return np.stack([right, cp * down - sp * fwd, cp * fwd + sp * down])

    def centre(self, pose) -> np.ndarray:
        return np.array([pose[0], pose[1], self.mount_height], np.float64)

    def project(self, points: np.ndarray, pose) -> tuple[np.ndarray, np.ndarray]:
        """World points `(n, 3)` to pixels `(n, 2)` and depths `(n,)` along the optical axis."""
        cam = (np.asarray(points, np.float64) - self.centre(pose)) @ self.rotation(pose[2]).T
        z = cam[:, 2]
        uv = cam[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None] * self.focal
        return uv + self.K[:2, 2], z

    def backproject(self, uv: np.ndarray, depth: np.ndarray, pose) -> np.ndarray:
        """Pixels `(n, 2)` at depths `(n,)` to world points `(n, 3)`."""
        rays = np.concatenate([(np.asarray(uv) - self.K[:2, 2]) / self.focal, np.ones((len(uv), 1))], 1)
        return (rays * np.asarray(depth)[:, None]) @ self.rotation(pose[2]) + self.centre(pose)


@dataclasses.dataclass(frozen=True)
class Frame:
    image: np.ndarray  # (H, W, 3) uint8 BGR
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, inf on the sky
    kind: np.ndarray  # (H, W) uint8 index into world.KINDS

    @property
    def gray(self) -> np.ndarray:
        return cv2.cvtColor(self.image, cv2.COLOR_BGR2GRAY)


@functools.lru_cache(maxsize=8)
def _rays(camera: Camera) -> np.ndarray:
    """Camera-frame rays `(H, W, 3)` with z = 1."""
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    return np.dstack([(u - camera.K[0, 2]) / camera.focal, (v - camera.K[1, 2]) / camera.focal,
                      np.ones(u.shape)]).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _sky_angles(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth relative to the heading and elevation `(H, W)` of every pixel."""
    d = _rays(camera).reshape(-1, 3) @ camera.rotation(0.0).astype(np.float32)
    az = np.arctan2(d[:, 1], d[:, 0]).reshape(camera.height, camera.width)
    el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])).reshape(camera.height, camera.width)
    return az.astype(np.float32), el.astype(np.float32)


def render(scene: Scene, camera: Camera, pose, *, seed: int = 0) -> Frame:
    """Renders the view from planar `pose = (x, y, yaw)`; `seed` draws the sensor noise."""
    pose = np.asarray(pose, np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite (x, y, yaw) array of shape (3,), got {pose!r}")
    image, depth, kind = _draw_sky(scene, camera, pose[2])
    _draw_ground(scene, camera, pose, image, depth, kind)
    _draw_quads(scene, camera, pose, image, depth, kind)
    return Frame(_expose(scene, camera, pose, image, depth, seed), depth, kind)


def _draw_sky(scene, camera, yaw):
    az, el = _sky_angles(camera)
    rows, cols = scene.sky.shape[:2]
    top, bottom = PANORAMA_ELEVATION
    map_x = np.mod((az + yaw) / (2 * np.pi) * cols, cols).astype(np.float32)
    map_y = ((top - el) / (top - bottom) * rows).astype(np.float32)
    image = cv2.remap(scene.sky, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).astype(np.float32)
    depth = np.full((camera.height, camera.width), np.inf, np.float32)
    return image, depth, np.full(depth.shape, KIND["sky"], np.uint8)


def _draw_ground(scene, camera, pose, image, depth, kind):
    """The lawn z = 0, one warp per band of rows sharing a mip level."""
    K, R, C = camera.K, camera.rotation(pose[2]), camera.centre(pose)
    v = np.arange(camera.height)
    ry = (v - K[1, 2]) / camera.focal
    denom = ry * np.cos(camera.pitch) + np.sin(camera.pitch)
    z = np.where(denom > 1e-6, camera.mount_height / np.maximum(denom, 1e-6), np.inf)
    rows = np.nonzero(z < MAX_RANGE)[0]
    if rows.size == 0:
        return
    world = scene.world
    ppm, period = world.grass_ppm, world.grass.shape[0] / world.grass_ppm
    # texels per pixel: horizontal z ppm / f, along the ground z^2 ppm / (f h); mip on their mean
    ratio = ppm * z[rows] / camera.focal * np.sqrt(np.maximum(z[rows] / camera.mount_height, 1.0))
    level = np.clip(np.round(np.log2(np.maximum(ratio, 1e-6))), 0, len(scene.grass) - 1).astype(int)
    offset = period * np.floor(C[:2] / period)
    patches = _ground_warp(world.patches, world.patches_ppm, 0, offset * 0, K, R, C, rows, camera.width)
    for lvl in np.unique(level):
        band = rows[level == lvl]
        tex = _ground_warp(scene.grass[lvl], ppm, lvl, offset, K, R, C, band, camera.width)
        r0, r1 = band[0], band[-1] + 1
        image[r0:r1] = tex * patches[r0 - rows[0]:r1 - rows[0], :, None]
    depth[rows] = z[rows, None].astype(np.float32)
    kind[rows] = KIND["ground"]


def _ground_warp(tex, ppm, level, offset, K, R, C, rows, width):
    """Warps a tileable ground texture of `ppm` texels/m (mip `level`) into image rows `rows`."""
    scale = 2.0**level / ppm
    o = np.array([offset[0] + 0.5 * scale, offset[1] + 0.5 * scale, 0.0]) - C
    H = K @ R @ np.stack([[scale, 0, 0], [0, scale, 0], o], 1)
    T = np.array([[1, 0, 0], [0, 1, -rows[0]], [0, 0, 1.0]])
    out = cv2.warpPerspective(tex, T @ H, (width, int(rows[-1] - rows[0] + 1)),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.astype(np.float32)


def _visible(quads, camera, pose) -> np.ndarray:
    """Indices of quads that may intersect the view frustum within MAX_RANGE."""
    rel = quads.centre - camera.centre(pose)
    fwd = np.array([np.cos(pose[2]), np.sin(pose[2]), 0.0])
    dist = np.linalg.norm(rel, axis=1)
    along = rel @ fwd
    lateral = np.sqrt(np.maximum(dist**2 - along**2, 0))
    tan_half = camera.width / 2 / camera.focal * 1.1
    in_cone = lateral < tan_half * np.maximum(along, 0) + 1.5 * quads.radius
    return np.nonzero((dist - quads.radius < MAX_RANGE) & (along > -quads.radius) & in_cone)[0]


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon `(n, 3)` against z >= NEAR."""
    out = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        if a[2] >= NEAR:
            out.append(a)
        if (a[2] >= NEAR) != (b[2] >= NEAR):
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _pixel_area(uv: np.ndarray) -> float:
    x, y = uv[:, 0], uv[:, 1]
    return 0.5 * abs(float(x[:-1] @ y[1:] - x[1:] @ y[:-1] + x[-1] * y[0] - x[0] * y[-1]))


def _world_area(poly: np.ndarray) -> float:
    p = poly[1:] - poly[0]
    c = np.cross(p[:-1], p[1:]).sum(0)
    return 0.5 * float(np.sqrt(c @ c))


def _draw_quads(scene, camera, pose, image, depth, kind):
    """Draws every visible quad: homography warp, polygon mask, exact plane depth, z-test."""
    if not scene.world.surfaces:
        return
    quads = scene.world.compiled()
    idx = _visible(quads, camera, pose)
    if idx.size == 0:
        return
    K, R, C = camera.K, camera.rotation(pose[2]), camera.centre(pose)
    cam = (quads.corners[idx] - C) @ R.T  # (n, 4, 3)
    normal = np.cross(quads.u_axis[idx], quads.v_axis[idx]) @ R.T
    dist = np.sum(normal * ((quads.origin[idx] - C) @ R.T), 1)
    cx, cy, f = K[0, 2], K[1, 2], camera.focal
    us, vs = (np.arange(camera.width) - cx) / f, (np.arange(camera.height) - cy) / f
    for n, i in enumerate(idx):
        poly = cam[n] if cam[n, :, 2].min() >= NEAR else _clip_near(cam[n])
        if len(poly) < 3:
            continue
        uv = poly[:, :2] / poly[:, 2:] * f + K[:2, 2]
        x0, y0 = max(int(uv[:, 0].min()), 0), max(int(uv[:, 1].min()), 0)
        x1 = min(int(np.ceil(uv[:, 0].max())) + 1, camera.width)
        y1 = min(int(np.ceil(uv[:, 1].max())) + 1, camera.height)
        if x1 <= x0 or y1 <= y0:
            continue
        tex = scene.textures[quads.texture[i]]
        u0, v0, u1, v1 = quads.rect[i]
        uax, vax = quads.u_axis[i], quads.v_axis[i]
        area = quads.area[i] if len(poly) == 4 else _world_area(poly)
        texels = area * ((u1 - u0) * (v1 - v0)) / quads.area[i]
        pixel_area = _pixel_area(uv)
        level = round(0.5 * np.log2(max(texels / max(pixel_area, 1e-6), 1e-6)))
        level = min(max(level, 0), len(tex.levels) - 1)
        s = 2.0**level
        o = quads.origin[i] + (0.5 * s - u0) / (u1 - u0) * uax + (0.5 * s - v0) / (v1 - v0) * vax
        H = K @ R @ np.stack([s * uax / (u1 - u0), s * vax / (v1 - v0), o - C], 1)
        H = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H
        warped = cv2.warpPerspective(tex.levels[level], H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(mask, np.round((uv - [x0, y0]) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        nc = normal[n]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (dist[n] / ((nc[1] * vs[y0:y1] + nc[2])[:, None] + nc[0] * us[None, x0:x1])).astype(np.float32)
        win = depth[y0:y1, x0:x1]
        draw = (mask > 0) & (warped[..., 3] >= 128) & (z > NEAR) & (z < win)
        win[draw] = z[draw]
        image[y0:y1, x0:x1][draw] = warped[..., :3][draw]
        kind[y0:y1, x0:x1][draw] = quads.kind[i]


def _expose(scene, camera, pose, image, depth, seed) -> np.ndarray:
    """Shadows through the depth map, aerial perspective, then gain, gamma and sensor noise."""
    app = scene.appearance
    if app.shadow_strength > 0:
        solid = np.isfinite(depth)
        z = np.where(solid, depth, np.float32(0.0))
        R, C = camera.rotation(pose[2]).astype(np.float32), camera.centre(pose).astype(np.float32)
        rx = ((np.arange(camera.width) - camera.K[0, 2]) / camera.focal).astype(np.float32)[None, :]
        ry = ((np.arange(camera.height) - camera.K[1, 2]) / camera.focal).astype(np.float32)[:, None]
        world = [C[k] + z * (R[0, k] * rx + R[1, k] * ry + R[2, k]) for k in range(3)]
        size = scene.shadow.shape[0]
        qx = (world[0] + world[2] * np.float32(np.cos(app.sun_azimuth))) * np.float32(SHADOW_PPM)
        qy = (world[1] + world[2] * np.float32(np.sin(app.sun_azimuth))) * np.float32(SHADOW_PPM)
        light = cv2.remap(scene.shadow, np.mod(qx, size), np.mod(qy, size), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_WRAP)
        image *= np.where(solid, light, np.float32(1.0))[..., None]
    solid = np.isfinite(depth)
    fade = np.exp(-np.where(solid, depth, 0.0) / np.float32(app.visibility))[..., None]
    image = image * fade + HAZE * (1.0 - fade)
    tone = np.clip(255.0 * app.gain * (np.arange(256) / 255.0) ** app.gamma, 0, 255).astype(np.uint8)
    out = cv2.LUT(np.clip(image, 0, 255).astype(np.uint8), tone)
    noise = scene.noise_bank(out.shape)
    rng = np.random.default_rng(seed)
    dy, dx = rng.integers(0, noise.shape[0] - out.shape[0]), rng.integers(0, noise.shape[1] - out.shape[1])
    window = noise[dy:dy + out.shape[0], dx:dx + out.shape[1]]
    return cv2.add(out.astype(np.int16), window, dtype=cv2.CV_8U)
