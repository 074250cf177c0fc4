"""A simulated city drive on a real map (the stand-in for the thesis's Oxford drive, 5.3.2): SUMO
traffic on the Helsinki road network of pyrosm's OpenStreetMap extract, an ego car with a 360 deg
planar lidar, written as dtrack recordings (dtrack.recording) and split geographically.

- Network: the extract as OSM XML (sims.osm_xml) -> netconvert with the map's own traffic
  signals, joined junction clusters, guessed sidewalks and crossings (`NETCONVERT_OPTIONS`),
  cached under ~/.cache/predictive-sensing/.
- Traffic: SUMO's randomTrips for cars, buses, bicycles and pedestrians (`DriveConfig.*_period`);
  `n_egos` ego cars (SUMO vehicles) each given a new random destination whenever they near the
  end of their route. The ego's pose at every 0.1 s step is its odometry (optionally noisy).
- Lidar: 1441 beams over 360 deg at the ego's centre, ray-cast analytically (sims.lidar) against
  building footprint edges, vehicles and cyclists as their oriented boxes (4 segments, SUMO's
  length and width), pedestrians and street furniture as circles; per-beam class labels.
- Frames: SUMO x east, y north, angles in degrees clockwise from north, positions at the front
  bumper. The project's world frame is X north, Y east, yaw clockwise from north
  (docs/conventions.md), so `yaw = radians(angle)`, `(X, Y) = (y, x)`, and the centre is the
  front minus half the length along the heading (`sumo_to_pose`).
- Split: the map is cut into square tiles, each train, val or test; a frame is kept only when
  its distance to every tile of another split exceeds `buffer / 2`, so frames of different
  splits are over `buffer` apart (wider than twice the grid's half-diagonal: no shared street).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dtrack.recording import Recording
from dtrack.scan import ScanConfig
from sims import lidar, osm_xml
from sims.cache import cache_root

VERSION = 1
CLASS_NAMES = ("building", "vehicle", "cyclist", "pedestrian", "furniture")
SPLITS = ("train", "val", "test")
NETCONVERT_OPTIONS = (
    "--geometry.remove", "--ramps.guess", "--roundabouts.guess", "--junctions.join",
    "--sidewalks.guess", "--crossings.guess", "--keep-edges.by-vclass",
    "passenger,bus,bicycle,pedestrian", "--remove-edges.isolated", "--keep-edges.components", "1",
    "--output.street-names", "--seed", "0", "--no-warnings")
_TYPEMAPS = ("osmNetconvert.typ.xml", "osmNetconvertPedestrians.typ.xml",
             "osmNetconvertBicycle.typ.xml")


@dataclasses.dataclass(frozen=True)
class DriveConfig:
    """The simulated drive (hashable; every field goes into the cache key)."""

    duration: float = 600.0
    """Seconds recorded per ego car (after `warmup`)."""
    warmup: float = 150.0
    """Seconds of traffic before the egos are inserted, so the streets are full."""
    n_egos: int = 4
    """Ego cars driving at once; each gives its own recordings."""
    seed: int = 0
    """Seed of SUMO, the demand, the ego destinations, the tiles and the odometry noise."""
    car_period: float = 1.2
    """Seconds between car departures over the whole network."""
    bus_period: float = 40.0
    """Seconds between bus departures."""
    bike_period: float = 4.0
    """Seconds between bicycle departures."""
    ped_period: float = 1.0
    """Seconds between pedestrian departures."""
    n_beams: int = 1441
    """Lidar beams over 360 deg (thesis: 1441)."""
    range_max: float = 30.0
    """Lidar range, metres; nothing beyond reads +inf."""
    odometry_noise: tuple[float, float] = (0.0, 0.0)
    """(a, b): per step, Gaussian noise of std a * |step| m on dx and dy, b rad on dtheta of the
    relative motion before the poses are integrated (0, 0: the engine's exact motion)."""
    tile_size: float = 200.0
    """Side of the square tiles of the geographic split, metres."""
    buffer: float = 40.0
    """Minimum distance between frames of different splits, metres."""
    val_fraction: float = 0.15
    test_fraction: float = 0.3
    """Fractions of the tiles given to validation and test."""
    min_frames: int = 20
    """Shorter pieces of drive in one split are dropped."""

    @property
    def scan(self) -> ScanConfig:
        return ScanConfig.uniform(self.n_beams, 360.0, range_max=self.range_max)

    @property
    def key(self) -> str:
        blob = json.dumps({**dataclasses.asdict(self), "version": VERSION,
                           "sumo": sumo_version(), "netconvert": NETCONVERT_OPTIONS},
                          sort_keys=True).encode()
        return hashlib.sha1(blob).hexdigest()[:12]


def sumo_home() -> pathlib.Path:
    import sumo  # optional dependency: pip install -e '.[drive]'

    return pathlib.Path(sumo.SUMO_HOME)


def sumo_version() -> str:
    from importlib.metadata import version

    return version("eclipse-sumo")


def _tool(name: str) -> str:
    return str(sumo_home() / "bin" / name)


# ------------------------------------------------------------------------------ network
def build_network() -> tuple[pathlib.Path, dict]:
    """The Helsinki SUMO network (cached, keyed by its options and the SUMO version), and its
    build record (seconds taken, versions, options)."""
    blob = json.dumps([VERSION, sumo_version(), NETCONVERT_OPTIONS, _TYPEMAPS]).encode()
    folder = cache_root() / f"sumo_net_{hashlib.sha1(blob).hexdigest()[:12]}"
    net, info_file = folder / "helsinki.net.xml", folder / "build.json"
    if net.is_file() and info_file.is_file():
        return net, json.loads(info_file.read_text())
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    osm = osm_xml.write_osm_xml(osm_xml.helsinki_pbf(), folder / "helsinki.osm")
    types = ",".join(str(sumo_home() / "data" / "typemap" / t) for t in _TYPEMAPS)
    subprocess.run([_tool("netconvert"), "--osm-files", str(osm), "--type-files", types,
                    *NETCONVERT_OPTIONS, "-o", str(net)], check=True, capture_output=True)
    import pyrosm

    info = {"seconds": round(time.perf_counter() - t0, 2), "sumo": sumo_version(),
            "pyrosm": pyrosm.__version__, "options": list(NETCONVERT_OPTIONS),
            "source": str(osm_xml.helsinki_pbf().name)}
    info_file.write_text(json.dumps(info, indent=1))
    return net, info


def static_world(net: pathlib.Path) -> dict[str, np.ndarray]:
    """Building edges `(S, 2, 2)` and furniture circles `(F, 2)`, `(F,)` in the world frame."""
    proj, pbf = osm_xml.Projection.from_net(net), osm_xml.helsinki_pbf()
    segs = []
    for ring in osm_xml.building_rings(pbf):
        xy = proj(ring)[:, ::-1]  # (east, north) -> (X north, Y east)
        segs.append(np.stack([xy[:-1], xy[1:]], 1))
    where, radius = osm_xml.furniture(pbf)
    return {"segments": np.concatenate(segs).astype(np.float64),
            "furniture": proj(where)[:, ::-1], "furniture_radius": radius}


# ------------------------------------------------------------------------------- traffic
def demand(cfg: DriveConfig, net: pathlib.Path, folder: pathlib.Path) -> list[pathlib.Path]:
    """randomTrips route files for cars, buses, bicycles and pedestrians."""
    end = cfg.warmup + cfg.duration
    kinds = {"car": ("passenger", cfg.car_period), "bus": ("bus", cfg.bus_period),
             "bike": ("bicycle", cfg.bike_period), "ped": (None, cfg.ped_period)}
    env = dict(os.environ, SUMO_HOME=str(sumo_home()))
    out = []
    for i, (name, (vclass, period)) in enumerate(kinds.items()):
        path = folder / f"{name}.rou.xml"
        args = [sys.executable, str(sumo_home() / "tools" / "randomTrips.py"), "-n", str(net),
                "-o", str(path), "-e", str(end), "--period", str(period), "--prefix", name,
                "--seed", str(cfg.seed * 10 + i), "--min-distance", "200", "--fringe-factor", "5"]
        if vclass is None:
            args += ["--pedestrians", "--max-distance", "1500"]
        else:
            args += ["--vehicle-class", vclass, "--vclass", vclass, "--validate",
                     "--trip-attributes", 'departLane="best" departSpeed="max"']
        subprocess.run(args, check=True, capture_output=True, env=env, cwd=folder)
        out.append(path)
    return out


def sumo_to_pose(x, y, angle_deg, length):
    """SUMO front-bumper position (x east, y north), angle (deg clockwise from north) and length
    -> project world pose `(..., 3)` (X north, Y east, yaw clockwise from north) of the centre."""
    yaw = np.radians(np.asarray(angle_deg, np.float64))
    cx = np.asarray(y, np.float64) - 0.5 * np.asarray(length) * np.cos(yaw)
    cy = np.asarray(x, np.float64) - 0.5 * np.asarray(length) * np.sin(yaw)
    return np.stack([cx, cy, (yaw + np.pi) % (2 * np.pi) - np.pi], -1)


def simulate(cfg: DriveConfig, net: pathlib.Path, routes: list[pathlib.Path],
             log=print) -> list[dict]:
    """Runs SUMO through traci; per ego a dict of `times (N,)`, `poses (N, 3)`, `piece (N,)`
    (a new piece after a re-insertion or teleport) and `agents`, a list of `(M, 6)` arrays
    (X, Y, yaw, length, width, class) of the agents within range at each step."""
    tools = str(sumo_home() / "tools")  # traci and sumolib ship inside eclipse-sumo
    if tools not in sys.path:
        sys.path.append(tools)
    import sumolib
    import traci
    import traci.constants as tc

    rng = np.random.default_rng(cfg.seed)
    edges = [e.getID() for e in sumolib.net.readNet(str(net)).getEdges()
             if e.allows("passenger") and e.getLength() > 20]
    cmd = [_tool("sumo"), "-n", str(net), "-r", ",".join(map(str, routes)), "--step-length",
           "0.1", "--seed", str(cfg.seed), "--no-step-log", "--no-warnings",
           "--time-to-teleport", "90", "--ignore-route-errors", "--lanechange.duration", "2",
           "--end",
           str(cfg.warmup + cfg.duration + 1)]
    traci.start(cmd, label=f"drive{cfg.key}")
    var = [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_LENGTH, tc.VAR_WIDTH, tc.VAR_VEHICLECLASS]
    egos = [f"ego{k}" for k in range(cfg.n_egos)]
    logs = [{"times": [], "poses": [], "front": [], "piece": [], "agents": []} for _ in egos]
    pieces, n_insert = [0] * cfg.n_egos, [0] * cfg.n_egos
    try:
        traci.simulation.subscribe([tc.VAR_DEPARTED_VEHICLES_IDS, tc.VAR_DEPARTED_PERSONS_IDS])
        for step in range(1, int(round((cfg.warmup + cfg.duration) / 0.1)) + 1):
            traci.simulationStep()  # one round trip: every subscription comes back with it
            now = round(step * 0.1, 3)
            if step % 1000 == 0:
                log(f"sumo: {now:.0f} of {cfg.warmup + cfg.duration:.0f} s, "
                    f"{traci.vehicle.getIDCount()} vehicles, {traci.person.getIDCount()} people")
            departed = traci.simulation.getSubscriptionResults()
            for v in departed.get(tc.VAR_DEPARTED_VEHICLES_IDS, ()):
                traci.vehicle.subscribe(v, var)
            for p in departed.get(tc.VAR_DEPARTED_PERSONS_IDS, ()):
                traci.person.subscribe(p, var[:4])
            if now < cfg.warmup:
                continue
            active = traci.vehicle.getAllSubscriptionResults()
            for k, ego in enumerate(egos):
                if ego not in active:
                    _insert(traci, ego, f"{ego}_{n_insert[k]}", edges, rng)
                    n_insert[k] += 1
                    pieces[k] += 1
                elif active[ego].get(tc.VAR_ROUTE_INDEX, 0) >= len(active[ego][tc.VAR_EDGES]) - 2:
                    _retarget(traci, ego, edges, rng)
            _record(cfg, traci, egos, logs, pieces, now)
    finally:
        traci.close()
    logs = [{k: (v if k == "agents" else np.asarray(v)) for k, v in log.items()} for log in logs]
    for log in logs:
        for p in np.unique(log["piece"]):
            sel = log["piece"] == p
            log["poses"][sel] = body_poses(log["front"][sel, :2], log["front"][sel, 2],
                                           log["poses"][sel][0, 2])
    return logs


def body_poses(front: np.ndarray, length: np.ndarray, yaw0: float) -> np.ndarray:
    """Poses `(N, 3)` of a car's body from its front-bumper track `(N, 2)` (world frame): the
    rear follows the front's path `length` metres behind, the body's axis is the chord from rear
    to front and its centre the chord's middle. SUMO's own angle is its lane's direction, which
    jumps where two lanes meet at an angle (and the centre reconstructed from it jumps metres),
    while a body dragged along the path turns smoothly. Before the front has travelled a length,
    the path is extended backwards along the first heading `yaw0`."""
    step = np.hypot(*np.diff(front, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(step)])
    back = s - length
    start = front[0] - np.outer(np.maximum(-back, 0.0), [np.cos(yaw0), np.sin(yaw0)])
    rear = np.stack([np.interp(np.maximum(back, 0.0), s, front[:, i]) for i in (0, 1)], -1)
    rear = np.where((back < 0)[:, None], start, rear)
    axis = front - rear
    yaw = np.arctan2(axis[:, 1], axis[:, 0])
    return np.concatenate([(front + rear) / 2, yaw[:, None]], -1)


def _insert(traci, ego, route_id, edges, rng):
    """Adds the ego on a random edge with a random destination; a no-op while an earlier
    insertion of it is still waiting for a gap in the traffic."""
    tc = traci.constants
    traci.route.add(route_id, [edges[rng.integers(len(edges))]])
    try:
        traci.vehicle.add(ego, route_id, typeID="DEFAULT_VEHTYPE", depart="now",
                          departLane="best")
    except traci.TraCIException:  # still waiting to be inserted
        return
    traci.vehicle.subscribe(ego, [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_LENGTH, tc.VAR_WIDTH,
                                  tc.VAR_VEHICLECLASS, tc.VAR_ROUTE_INDEX, tc.VAR_EDGES])
    _retarget(traci, ego, edges, rng)


def _retarget(traci, ego, edges, rng):
    for _ in range(20):  # a random edge may be unreachable from here: try another
        try:
            traci.vehicle.changeTarget(ego, edges[rng.integers(len(edges))])
            return
        except traci.TraCIException:
            continue


def agent_class(vclass: str) -> int:
    """Index into CLASS_NAMES of a SUMO vehicle class: bicycles are cyclists, pedestrians
    pedestrians, everything else (passenger, bus, delivery, ...) a vehicle."""
    return {"bicycle": 2, "pedestrian": 3}.get(vclass, 1)


def _agent_table(traci) -> tuple[list[str], np.ndarray]:
    """Ids and `(M, 6)` (X, Y, yaw, length, width, class) of every vehicle and person."""
    tc = traci.constants
    ids, raw = [], []
    for domain, cls in ((traci.vehicle, None), (traci.person, 3)):
        for aid, r in domain.getAllSubscriptionResults().items():
            if tc.VAR_POSITION not in r:
                continue
            c = cls if cls is not None else agent_class(r[tc.VAR_VEHICLECLASS])
            ids.append(aid)
            raw.append((*r[tc.VAR_POSITION], r[tc.VAR_ANGLE], r[tc.VAR_LENGTH], r[tc.VAR_WIDTH],
                        c))
    raw = np.asarray(raw, np.float64).reshape(-1, 6)
    pose = sumo_to_pose(raw[:, 0], raw[:, 1], raw[:, 2], raw[:, 3]).reshape(-1, 3)
    return ids, np.concatenate([pose, raw[:, 3:]], 1)


def _record(cfg, traci, egos, logs, pieces, now):
    ids, table = _agent_table(traci)
    ids = np.asarray(ids)
    for k, ego in enumerate(egos):
        mine = ids == ego
        if not mine.any():
            continue
        pose, length = table[mine][0, :3], table[mine][0, 3]
        if np.any(np.abs(pose[:2]) > 1e7):  # SUMO's INVALID position before insertion
            continue
        front = pose[:2] + 0.5 * length * np.array([np.cos(pose[2]), np.sin(pose[2])])
        log = logs[k]
        if log["poses"] and np.hypot(*(pose[:2] - log["poses"][-1][:2])) > 5.0:
            pieces[k] += 1  # a teleport: the odometry would jump
        near = (np.hypot(table[:, 0] - pose[0], table[:, 1] - pose[1]) < cfg.range_max + 5) & ~mine
        log["times"].append(now)
        log["poses"].append(pose)
        log["front"].append((*front, length))
        log["piece"].append(pieces[k])
        log["agents"].append(table[near, :6].astype(np.float32))


# --------------------------------------------------------------------------------- lidar
def _box_segments(agents: np.ndarray) -> np.ndarray:
    """Oriented boxes `(M, 6)` (X, Y, yaw, length, width, class) -> edges `(M, 4, 2, 2)`."""
    c, s = np.cos(agents[:, 2]), np.sin(agents[:, 2])
    hl, hw = agents[:, 3] / 2, agents[:, 4] / 2
    corners = []
    for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1)):  # front-right, front-left, ...
        corners.append(np.stack([agents[:, 0] + a * hl * c - b * hw * s,
                                 agents[:, 1] + a * hl * s + b * hw * c], -1))
    corners = np.stack(corners, 1)  # (M, 4, 2)
    return np.stack([corners, np.roll(corners, -1, axis=1)], 2)


def _point_segment_distance(p: np.ndarray, segs: np.ndarray) -> np.ndarray:
    a, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    t = np.clip(np.sum((p - a) * d, -1) / np.maximum(np.sum(d * d, -1), 1e-12), 0.0, 1.0)
    return np.hypot(*(a + t[:, None] * d - p).T)


def frame_scene(cfg: DriveConfig, world: dict, pose: np.ndarray, agents: np.ndarray,
                max_segments: int, max_circles: int):
    """Padded primitives of one frame in the world frame: segments `(S, 2, 2)`, their class and
    mask, circles `(C, 2)`, radii, class and mask; the nearest are kept if there are more."""
    reach = cfg.range_max + 1.0
    near = _point_segment_distance(pose[:2], world["segments"]) < reach
    segs, seg_cls = [world["segments"][near]], [np.zeros(int(near.sum()), np.int32)]
    boxes = agents[agents[:, 5] != 3]
    segs.append(_box_segments(boxes).reshape(-1, 2, 2))
    seg_cls.append(np.repeat(boxes[:, 5].astype(np.int32), 4))
    segs, seg_cls = np.concatenate(segs), np.concatenate(seg_cls)
    if len(segs) > max_segments:
        keep = np.argsort(_point_segment_distance(pose[:2], segs))[:max_segments]
        segs, seg_cls = segs[keep], seg_cls[keep]
    peds = agents[agents[:, 5] == 3]
    f_near = np.hypot(*(world["furniture"] - pose[:2]).T) < reach
    centres = np.concatenate([peds[:, :2], world["furniture"][f_near]])
    radii = np.concatenate([np.maximum(np.maximum(peds[:, 3], peds[:, 4]) / 2, 0.25),
                            world["furniture_radius"][f_near]])
    circ_cls = np.concatenate([np.full(len(peds), 3), np.full(int(f_near.sum()), 4)])
    if len(centres) > max_circles:
        keep = np.argsort(np.hypot(*(centres - pose[:2]).T))[:max_circles]
        centres, radii, circ_cls = centres[keep], radii[keep], circ_cls[keep]
    return (_pad(segs, max_segments), _pad(seg_cls, max_segments, -1),
            _pad(centres, max_circles), _pad(radii, max_circles), _pad(circ_cls, max_circles, -1))


def _pad(a: np.ndarray, n: int, fill=0.0) -> np.ndarray:
    out = np.full((n, *a.shape[1:]), fill, a.dtype if a.size else np.float64)
    out[:len(a)] = a
    return out


def _to_local(pose, pts):
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = pts - jnp.broadcast_to(pose[:2], pts.shape)
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _cast_one(n_beams, range_max, pose, segs, seg_cls, centres, radii, circ_cls):
    scene = lidar.Scene(_to_local(pose, centres), radii, circ_cls >= 0,
                        _to_local(pose, segs), seg_cls >= 0)
    ranges, hit = lidar.scan_with_hits(lidar.LidarConfig(n_beams, 360.0), scene, range_max)
    classes = jnp.concatenate([circ_cls, seg_cls.astype(circ_cls.dtype)])[hit]
    miss = ranges >= range_max
    return jnp.where(miss, jnp.inf, ranges), jnp.where(miss, -1, classes)


_cast = jax.jit(jax.vmap(_cast_one, in_axes=(None, None, 0, 0, 0, 0, 0, 0)),
                static_argnums=(0, 1))


def cast(cfg: DriveConfig, world: dict, poses: np.ndarray, agents: list[np.ndarray],
         max_segments: int = 256, max_circles: int = 96, chunk: int = 64):
    """Lidar ranges `(N, n_beams)` float32 (+inf: no return) and per-beam class `(N, n_beams)`
    int16 (index into CLASS_NAMES, -1 none) of the frames at `poses (N, 3)` (world frame)."""
    ranges, labels = [], []
    for start in range(0, len(poses), chunk):
        idx = list(range(start, min(start + chunk, len(poses))))
        idx += [idx[-1]] * (chunk - len(idx))  # one shape, one compilation
        parts = [frame_scene(cfg, world, poses[i], agents[i], max_segments, max_circles)
                 for i in idx]
        stacked = [np.stack(p).astype(np.int32 if p[0].dtype.kind == "i" else np.float32)
                   for p in zip(*parts)]
        r, lab = _cast(cfg.n_beams, float(cfg.range_max), poses[idx].astype(np.float32),
                       *stacked)
        real = min(chunk, len(poses) - start)
        ranges.append(np.asarray(r)[:real])
        labels.append(np.asarray(lab)[:real])
    return np.concatenate(ranges), np.concatenate(labels).astype(np.int16)


# --------------------------------------------------------------------------------- split
def tile_classes(cfg: DriveConfig, boundary) -> tuple[np.ndarray, np.ndarray]:
    """Split index (0 train, 1 val, 2 test) of every tile `(nx, ny)` over the world box, and the
    box's lower corner (X, Y) in the world frame."""
    lo = np.array([boundary[1], boundary[0]]) - cfg.tile_size  # (north, east), with a margin
    hi = np.array([boundary[3], boundary[2]]) + cfg.tile_size
    shape = tuple(np.ceil((hi - lo) / cfg.tile_size).astype(int))
    u = np.random.default_rng(cfg.seed + 7).random(shape)
    cls = np.where(u < cfg.test_fraction, 2, np.where(u < cfg.test_fraction + cfg.val_fraction,
                                                      1, 0))
    return cls, lo


def frame_split(cfg: DriveConfig, tiles: np.ndarray, lo: np.ndarray, xy: np.ndarray):
    """Split of each frame at `xy (N, 2)`: its tile's, or -1 where a tile of another split lies
    within `buffer / 2` (those frames are dropped)."""
    ij = np.floor((xy - lo) / cfg.tile_size).astype(int)
    own = tiles[ij[:, 0], ij[:, 1]]
    out = own.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            ni, nj = ij[:, 0] + di, ij[:, 1] + dj
            other = tiles[np.clip(ni, 0, tiles.shape[0] - 1), np.clip(nj, 0, tiles.shape[1] - 1)]
            box_lo = lo + np.stack([ni, nj], -1) * cfg.tile_size
            gap = np.maximum(np.maximum(box_lo - xy, xy - box_lo - cfg.tile_size), 0.0)
            near = np.hypot(gap[:, 0], gap[:, 1]) <= cfg.buffer / 2
            out = np.where(near & (other != own), -1, out)
    return out


# ------------------------------------------------------------------------------ odometry
def odometry(cfg: DriveConfig, poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Poses integrated from the relative motions with `cfg.odometry_noise` added (exact when
    the noise is zero)."""
    a, b = cfg.odometry_noise
    if a == 0 and b == 0:
        return poses
    rel = Recording("x", np.arange(len(poses)), np.zeros((len(poses), 1)), ScanConfig(1, 0.0, 0.0),
                    poses).ego().astype(np.float64)
    step = np.hypot(rel[:, 0], rel[:, 1])
    rel[1:, :2] += a * step[1:, None] * rng.standard_normal((len(poses) - 1, 2))
    rel[1:, 2] += b * rng.standard_normal(len(poses) - 1)
    out = [poses[0]]
    for dx, dy, dth in rel[1:]:
        x, y, th = out[-1]
        out.append((x + np.cos(th) * dx - np.sin(th) * dy, y + np.sin(th) * dx + np.cos(th) * dy,
                    (th + dth + np.pi) % (2 * np.pi) - np.pi))
    return np.asarray(out)


# -------------------------------------------------------------------------------- driver
def runs(split: np.ndarray, piece: np.ndarray, min_frames: int):
    """(start, stop, split) of the maximal runs of frames in one split and one piece of drive,
    at least `min_frames` long (split -1, the buffer, is never a run)."""
    change = np.flatnonzero((np.diff(split) != 0) | (np.diff(piece) != 0)) + 1
    bounds = np.concatenate([[0], change, [len(split)]])
    return [(int(a), int(b), int(split[a])) for a, b in zip(bounds[:-1], bounds[1:])
            if split[a] >= 0 and b - a >= min_frames]


def generate(cfg: DriveConfig, folder: pathlib.Path | None = None,
             log=print) -> tuple[list[pathlib.Path], dict]:
    """The drive's recordings (one `.npz` per piece of drive inside one split; `meta['split']`
    says which) and its record (`drive.json`: timings, densities, frame counts). Generated once
    into `folder` (default: the cache, keyed by `cfg.key`) and read from there afterwards."""
    folder = pathlib.Path(folder or cache_root() / f"sumo_drive_{cfg.key}")
    record_file = folder / "drive.json"
    if record_file.is_file():
        record = json.loads(record_file.read_text())
        return [folder / f for f in record["recordings"]], record
    folder.mkdir(parents=True, exist_ok=True)
    times = {}
    t0 = time.perf_counter()
    net, net_info = build_network()
    times["network_s"] = net_info["seconds"]
    t = time.perf_counter()
    routes = demand(cfg, net, folder)
    times["demand_s"] = time.perf_counter() - t
    t = time.perf_counter()
    logs = simulate(cfg, net, routes, log)
    times["sumo_s"] = time.perf_counter() - t
    log(f"sumo: {times['sumo_s']:.0f} s for {cfg.warmup + cfg.duration:.0f} s of traffic")
    t = time.perf_counter()
    world = static_world(net)
    tiles, lo = tile_classes(cfg, osm_xml.Projection.from_net(net).boundary)
    rng = np.random.default_rng(cfg.seed + 11)
    files, counts, agents_near = [], {s: 0 for s in SPLITS}, []
    for k, ego in enumerate(logs):
        if len(ego["times"]) < cfg.min_frames:
            continue
        split = frame_split(cfg, tiles, lo, ego["poses"][:, :2])
        for a, b, s in runs(split, ego["piece"], cfg.min_frames):
            ranges, labels = cast(cfg, world, ego["poses"][a:b], ego["agents"][a:b])
            agents_near += [len(x) for x in ego["agents"][a:b]]
            name = f"{SPLITS[s]}_ego{k}_{a:06d}"
            rec = Recording(name, ego["times"][a:b], ranges, cfg.scan,
                            odometry(cfg, ego["poses"][a:b], rng), labels, CLASS_NAMES,
                            meta={"source": "sims.sumo_drive", "split": SPLITS[s], "ego": k,
                                  "timestamps": "recorded", "first_step": a,
                                  "frames": "project world: X north, Y east, yaw clockwise",
                                  "odometry_noise": list(cfg.odometry_noise)})
            files.append(rec.save(folder / f"{name}.npz").name)
            counts[SPLITS[s]] += b - a
    times["lidar_s"] = time.perf_counter() - t
    times["total_s"] = time.perf_counter() - t0
    record = {"config": dataclasses.asdict(cfg), "network": net_info, "timings": times,
              "frames": counts, "recordings": files, "class_names": list(CLASS_NAMES),
              "mean_agents_within_range": float(np.mean(agents_near)) if agents_near else 0.0,
              "tiles": {SPLITS[i]: int((tiles == i).sum()) for i in range(3)},
              "static": {"building_edges": len(world["segments"]),
                         "furniture": len(world["furniture"])}}
    record_file.write_text(json.dumps(record, indent=1))
    log(f"drive: {counts} frames in {len(files)} recordings, {times['total_s']:.0f} s")
    return [folder / f for f in files], record
