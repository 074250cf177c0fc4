"""The data collection of thesis section 3.3: one teach and seven offset repeats per route.

`collect_route` renders a route's teach pass and its repeats at the thesis offsets, each run under
its own seeded appearance, and caches the result as `.npz` under `cache_dir` (keyed by a hash of
everything that determines it: the configuration, the package's source and the OpenCV and NumPy
versions (`code_fingerprint`), and the world's fingerprint for its layout and textures), because
rendering is the slow part of the experiment.
`vocabulary_descriptors` drives the third route once and returns all its ORB descriptors.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from pathlib import Path

import numpy as np

from sims.teach_repeat import runs
from sims.teach_repeat.appearance import Scene, prepare_scene, sample_appearance
from sims.teach_repeat.localiser import LocaliserConfig
from sims.teach_repeat.park import build_park
from sims.teach_repeat.renderer import Camera
from sims.teach_repeat.routes import OFFSETS, ROUTES, Controller, sample_route
from sims.teach_repeat.world import World

@functools.cache
def code_fingerprint() -> str:
    """Hash of this package's source and of the OpenCV and NumPy versions: a cached route is
    reused only by the code that made it, so an edited renderer or localiser, or another
    OpenCV, can never read stale data."""
    import cv2

    h = hashlib.sha1(f"{cv2.__version__}/{np.__version__}".encode())
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Everything that determines the collected data."""

    world_seed: int = 0
    seed: int = 0  # appearance, controller and noise seeds of all runs
    camera: Camera = Camera()
    localiser: LocaliserConfig = LocaliserConfig()
    keyframe_spacing: float = 0.5  # metres between teach keyframes
    repeat_spacing: float = 1.0  # metres of taught path between repeat frames
    offsets: tuple[float, ...] = OFFSETS
    controller: Controller = Controller()
    variability: tuple[tuple[str, float], ...] = (("A", 1.0), ("B", 1.0), ("C", 1.0))  # weather change per route
    n_far_trees: int = 80

    def __post_init__(self):
        if not self.keyframe_spacing > 0 or not self.repeat_spacing > 0:
            raise ValueError(f"keyframe_spacing and repeat_spacing must be > 0 metres, got "
                             f"{self.keyframe_spacing}, {self.repeat_spacing}")
        if not self.offsets or any(abs(o) > 5 for o in self.offsets):
            raise ValueError(f"offsets must be a non-empty tuple within [-5, 5] m, got {self.offsets}")

    def variability_of(self, route: str) -> float:
        return dict(self.variability).get(route, 1.0)

    def key(self, route: str, world: World | None = None) -> str:
        """Cache key of one route's data: everything but the other routes' variability, and the
        fingerprint of `world` (built from `world_seed` when None)."""
        shared = dataclasses.replace(self, variability=())
        text = (f"{code_fingerprint()}/{route}/{self.variability_of(route)}/"
                f"{shared!r}/{_world(self, world).fingerprint()}")
        return hashlib.sha1(text.encode()).hexdigest()[:16]


def _world(cfg: CollectConfig, world: World | None) -> World:
    return world if world is not None else build_park(cfg.world_seed, n_far_trees=cfg.n_far_trees)


def _run_rng(cfg: CollectConfig, route: str, run: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, ord(route), run])


def run_scene(route: str, run: int, cfg: CollectConfig, world: World) -> tuple[Scene, int]:
    """Scene and render seed of run `run` of a route (0 the teach pass, i the repeat at offsets[i - 1])."""
    rng = _run_rng(cfg, route, run)
    scene = prepare_scene(world, sample_appearance(rng, cfg.variability_of(route)))
    return scene, int(rng.integers(2**31))


def collect_route(route: str, cfg: CollectConfig, *, cache_dir: Path | None = None,
                  world: World | None = None, progress=None) -> tuple[runs.TeachMap, list[runs.RepeatRun]]:
    """Teach map and repeat runs (one per offset, in `cfg.offsets` order) of route 'A' or 'B'."""
    if route not in ROUTES:
        raise ValueError(f"route must be one of {sorted(ROUTES)}, got {route!r}")
    world = _world(cfg, world)
    file = None if cache_dir is None else Path(cache_dir) / f"route{route}_{cfg.key(route, world)}.npz"
    if file is not None and file.exists():
        return runs.load(file)
    path = sample_route(ROUTES[route])
    scene, seed = run_scene(route, 0, cfg, world)
    taught = runs.teach(scene, cfg.camera, path, cfg.keyframe_spacing, cfg.localiser, seed=seed)
    repeats = []
    for i, offset in enumerate(cfg.offsets):
        scene, seed = run_scene(route, i + 1, cfg, world)
        repeats.append(runs.repeat(scene, cfg.camera, path, taught, offset, cfg.repeat_spacing,
                                   cfg.localiser, cfg.controller, seed=seed))
        if progress is not None:
            progress(route, i + 1, len(cfg.offsets))
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        runs.save(file, taught, repeats)
    return taught, repeats


def vocabulary_descriptors(cfg: CollectConfig, *, route: str = "C", cache_dir: Path | None = None,
                           world: World | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All ORB descriptors `(F, 32)` uint8 of one teach pass along the vocabulary route, and the
    offsets `(N + 1,)` of its N images' descriptors (image k owns `start[k]:start[k + 1]`)."""
    world = _world(cfg, world)
    file = None if cache_dir is None else Path(cache_dir) / f"vocab{route}_{cfg.key(route, world)}.npz"
    if file is not None and file.exists():
        with np.load(file) as z:
            return z["descriptors"], z["start"]
    scene, seed = run_scene(route, 0, cfg, world)
    taught = runs.teach(scene, cfg.camera, sample_route(ROUTES[route]), cfg.keyframe_spacing * 2,
                        cfg.localiser, seed=seed)
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(file, descriptors=taught.descriptors, start=taught.start)
    return taught.descriptors, taught.start
