"""Ray tracing and rasterisation of sims.lidar against hand-built scenes with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import geometry
from sims.geometry import GridConfig
from sims import lidar
from sims.lidar import LidarConfig, Scene, unoccluded

# Jitted once per shape: far faster in tests than op-by-op dispatch.
scan = jax.jit(lidar.scan, static_argnums=0)
rasterise = jax.jit(lidar.rasterise, static_argnums=(0, 1))

LIDAR = LidarConfig()
GRID = GridConfig(45, 45, 1.0)  # sensor at cell (22, 22)
MAX_RANGE = 40.0


def _raster(scene, lidar=LIDAR, grid=GRID):
    ranges = scan(lidar, scene, MAX_RANGE)
    vis, occ = rasterise(lidar, grid, ranges, MAX_RANGE)
    return np.asarray(ranges), np.asarray(vis), np.asarray(occ)


def test_beam_layout():
    angles = LIDAR.angles
    assert angles.shape == (1441,)
    np.testing.assert_allclose(np.rad2deg(angles[[0, 720, 1440]]), [-180.0, 0.0, 180.0], atol=1e-4)
    np.testing.assert_allclose(np.rad2deg(np.diff(angles)), 0.25, atol=1e-4)
    narrow = LidarConfig(n_beams=1081, fov_deg=270.0)
    np.testing.assert_allclose(np.rad2deg(narrow.angles[[0, -1]]), [-135.0, 135.0], atol=1e-4)


def test_circle_straight_ahead_golden():
    """A circle of radius 2 centred 10 ahead: the beam ahead returns at 8, i.e. cell (14, 22)."""
    ranges, vis, occ = _raster(Scene.from_circles([[10.0, 0.0]], [2.0]))
    assert ranges[720] == pytest.approx(8.0, abs=1e-5)
    column_vis, column_occ = vis[:, 22], occ[:, 22]
    assert column_occ[14] == 1 and column_vis[14] == 1  # the hit cell
    assert np.all(column_vis[15:23] == 1) and np.all(column_occ[15:23] == 0)  # free before it
    assert np.all(column_vis[:14] == 0) and np.all(column_occ[:14] == 0)  # shadow behind it
    assert np.all(column_vis[23:] == 1) and np.all(column_occ[23:] == 0)  # free behind sensor
    # Away from the shadow cone, every cell is visible and free (the grid is within max range).
    xy = geometry.cell_centres(GRID)
    bearing, dist = np.arctan2(xy[..., 1], xy[..., 0]), np.hypot(xy[..., 0], xy[..., 1])
    cone = np.abs(bearing) <= np.arcsin(2.0 / 10.0) + np.deg2rad(0.25)
    assert np.all(vis[~cone] == 1)
    # Every occupied cell holds an end point, so its square touches the circle's boundary.
    on_circle = np.abs(np.hypot(xy[..., 0] - 10.0, xy[..., 1]) - 2.0) <= np.sqrt(0.5) + 1e-6
    assert np.all(on_circle[occ == 1])
    # Inside the cone, cells well past the circle are unobserved, cells well before it free.
    inner = np.abs(bearing) <= np.arcsin(2.0 / 10.0) - np.deg2rad(0.25)
    assert np.all(vis[inner & (dist > 12.5)] == 0)
    assert np.all(vis[cone & (dist < 7.0)] == 1) and np.all(occ[cone & (dist < 7.0)] == 0)
    assert occ.sum() >= 3  # the visible arc of the circle spans several cells


def _reference_ranges(angles, centres, radii, max_range, step=1e-3):
    """Slow reference: march along each ray and report the first sample inside a circle."""
    t = np.arange(0.0, max_range, step)
    pts = t[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None, :]
    inside = np.zeros(pts.shape[:2], bool)
    for c, r in zip(centres, radii):
        inside |= np.sum((pts - c) ** 2, -1) <= r**2
    first = np.where(inside.any(1), inside.argmax(1), len(t) - 1)
    return np.where(inside.any(1), t[first], max_range)


def test_ranges_match_ray_marching():
    rng = np.random.default_rng(0)
    centres = rng.uniform(-15, 15, (6, 2)).astype(np.float32)
    centres = centres[np.linalg.norm(centres, axis=1) > 3.0]
    radii = rng.uniform(0.5, 2.0, len(centres)).astype(np.float32)
    ranges = np.asarray(scan(LIDAR, Scene.from_circles(centres, radii), 20.0))
    beams = np.arange(0, 1441, 7)
    ref = _reference_ranges(LIDAR.angles[beams].astype(np.float64), centres, radii, 20.0)
    np.testing.assert_allclose(ranges[beams], ref, atol=2e-3)
    assert np.sum(ranges < 20.0) > 50  # the scene is not empty


def test_invalid_circles_and_max_range_ignored():
    scene = Scene.from_circles([[10.0, 0.0], [0.0, 5.0]], [2.0, 1.0], [False, True])
    ranges = np.asarray(scan(LIDAR, scene, MAX_RANGE))
    assert ranges[720] == MAX_RANGE and ranges[1080] == pytest.approx(4.0, abs=1e-5)
    far = np.asarray(scan(LIDAR, Scene.from_circles([[50.0, 0.0]], [2.0]), MAX_RANGE))
    assert np.all(far == MAX_RANGE)


def test_segment_hits():
    """A wall x = 5 for y in [-3, 3]: range 5 / cos(bearing) inside atan(3/5), a miss outside."""
    ranges = np.asarray(scan(LIDAR, Scene.from_segments([[[5.0, -3.0], [5.0, 3.0]]]), MAX_RANGE))
    a = LIDAR.angles
    hit = np.abs(a) < np.arctan2(3.0, 5.0) - 1e-3
    miss = np.abs(a) > np.arctan2(3.0, 5.0) + 1e-3
    np.testing.assert_allclose(ranges[hit], 5.0 / np.cos(a[hit]), rtol=1e-5)
    assert np.all(ranges[miss] == MAX_RANGE)
    # A wall seen edge-on (parallel to its beam) and one behind a circle: the nearest object wins.
    scene = Scene(
        centres=jnp.array([[3.0, 0.0]]), radii=jnp.array([1.0]), circle_valid=jnp.array([True]),
        segments=jnp.array([[[5.0, -3.0], [5.0, 3.0]], [[0.0, 2.0], [0.0, 9.0]]]),
        segment_valid=jnp.array([True, True]),
    )
    ranges = np.asarray(scan(LIDAR, scene, MAX_RANGE))
    assert ranges[720] == pytest.approx(2.0, abs=1e-5)  # the circle, in front of the wall
    assert ranges[1080] == MAX_RANGE  # a segment seen exactly edge-on is not hit
    assert ranges[720 + 100] == pytest.approx(5.0 / np.cos(a[820]), rel=1e-5)


def test_segment_wall_rasterises_as_a_line():
    _, vis, occ = _raster(Scene.from_segments([[[5.0, -3.0], [5.0, 3.0]]]))
    assert np.all(occ[17, 20:25] == 1)  # x = 5 is row 17; y in [-2, 2]
    assert np.all(vis[:17, 21:24] == 0)  # shadow behind the wall
    assert occ.sum() == occ[17].sum()  # nothing else returns


def test_occupancy_implies_visibility_random_scenes():
    rng = np.random.default_rng(1)
    for _ in range(5):
        centres = rng.uniform(-20, 20, (12, 2)).astype(np.float32)
        centres = centres[np.linalg.norm(centres, axis=1) > 3.0]
        _, vis, occ = _raster(Scene.from_circles(centres, 1.75))
        assert occ.sum() > 0 and np.all(occ <= vis)
        truth = np.asarray(unoccluded(GRID, jnp.asarray(centres), jnp.full(len(centres), 1.75),
                                      jnp.ones(len(centres), bool)).occupancy)
        # Every return is inside an object or in a cell touching one.
        near = _dilate(truth)
        assert np.all(near[occ == 1] == 1)


def _dilate(mask):
    padded = np.pad(mask, 1)
    h, w = mask.shape
    return np.max([padded[i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=0)


def test_sensor_cell_always_visible():
    # A sensor inside an object reads 0 on every beam: its own cell holds every return and is
    # the only cell it observes. With nothing around, its cell is visible and free.
    _, vis, occ = _raster(Scene.from_circles([[0.2, 0.0]], [1.0]))
    assert vis[22, 22] == 1 and occ[22, 22] == 1
    assert vis.sum() == 1 and occ.sum() == 1
    _, vis, occ = _raster(Scene.from_circles([[20.0, 0.0]], [1.0]))
    assert vis[22, 22] == 1 and occ[22, 22] == 0


def test_narrow_field_of_view_leaves_the_back_unobserved():
    lidar = LidarConfig(n_beams=1081, fov_deg=270.0)
    _, vis, occ = _raster(Scene.from_circles(np.zeros((0, 2)), np.zeros(0)), lidar)
    assert vis[30, 22] == 0  # straight behind (bearing 180 deg)
    assert vis[14, 22] == 1 and vis[22, 30] == 1 and vis[30, 32] == 1  # ahead, right, back-right
    assert occ.sum() == 0


def test_offset_grid_origin():
    """A forward-looking grid with the sensor on the bottom row sees the circle ahead at row -8."""
    grid = GridConfig(20, 11, 1.0, origin=(19.0, 5.0))
    _, vis, occ = _raster(Scene.from_circles([[10.0, 0.0]], [2.0]), grid=grid)
    assert occ[11, 5] == 1 and vis[19, 5] == 1 and vis[10, 5] == 0


def test_unoccluded_golden():
    centres = jnp.array([[10.0, 0.0], [0.0, -10.0], [0.0, 10.0]])
    truth = unoccluded(GRID, centres, jnp.array([2.0, 1.0, 1.0]), jnp.array([True, True, False]),
                       classes=jnp.array([1, 2, 2]))
    occ, ids, labels = map(np.asarray, truth)
    # Lattice points within radius 2: 13; within radius 1: 5.
    assert occ.sum() == 13 + 5
    assert np.sum(ids == 0) == 13 and np.sum(ids == 1) == 5 and np.sum(ids == 2) == 0
    assert ids[12, 22] == 0 and labels[12, 22] == 1  # circle 0 centre at x = 10
    assert ids[22, 12] == 1 and labels[22, 12] == 2  # circle 1 centre at y = -10
    assert np.all((labels >= 0) == (occ == 1))


def test_shapes_dtypes_and_jit():
    scene = Scene.from_circles(jnp.array([[10.0, 0.0]]), jnp.array([2.0]))

    @jax.jit
    def run(scene):
        ranges = scan(LIDAR, scene, MAX_RANGE)
        return ranges, *rasterise(LIDAR, GRID, ranges, MAX_RANGE)

    ranges, vis, occ = run(scene)
    assert ranges.shape == (1441,) and ranges.dtype == jnp.float32
    assert vis.shape == occ.shape == (45, 45)
    assert vis.dtype == occ.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(vis), _raster(scene)[1])


# ----------------------------------------------------------------------------- artefacts
imperfect = jax.jit(lidar.imperfect, static_argnames=())


def test_imperfect_with_zero_artefacts_is_the_identity():
    ranges = jnp.asarray(np.random.default_rng(0).uniform(1.0, MAX_RANGE, 500), jnp.float32)
    ranges = ranges.at[::7].set(MAX_RANGE)
    out = imperfect(jax.random.PRNGKey(0), ranges, jnp.zeros(500), MAX_RANGE)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(ranges))


def test_scan_with_hits_names_the_primitive_hit():
    scene = Scene.from_circles([[5.0, 0.0]], [1.0])
    scene = Scene(scene.centres, scene.radii, scene.circle_valid,
                  jnp.asarray([[[10.0, -50.0], [10.0, 50.0]]]), jnp.ones((1,), bool))
    ranges, hit = jax.jit(lidar.scan_with_hits, static_argnums=0)(LIDAR, scene, MAX_RANGE)
    ahead = int(np.argmin(np.abs(LIDAR.angles)))
    side = int(np.argmin(np.abs(LIDAR.angles - np.deg2rad(30.0))))
    assert int(hit[ahead]) == 0 and np.isclose(float(ranges[ahead]), 4.0, atol=1e-4)
    assert int(hit[side]) == 1  # the wall (segment 0 = primitive n_circles + 0)
    np.testing.assert_allclose(float(ranges[side]), 10.0 / np.cos(np.deg2rad(30.0)), atol=1e-3)


def test_dropouts_read_max_range_at_their_rate():
    n = 20000
    ranges = jnp.full((n,), 8.0)
    drop = jnp.where(jnp.arange(n) < n // 2, 0.3, 0.0)
    out = np.asarray(imperfect(jax.random.PRNGKey(1), ranges, drop, MAX_RANGE))
    assert set(np.unique(out)) == {8.0, MAX_RANGE}
    assert abs(np.mean(out[: n // 2] == MAX_RANGE) - 0.3) < 0.02
    assert np.all(out[n // 2:] == 8.0)


def test_range_noise_has_its_std_and_spares_no_returns():
    n = 20000
    ranges = jnp.full((n,), 8.0).at[::2].set(MAX_RANGE)
    out = np.asarray(imperfect(jax.random.PRNGKey(2), ranges, jnp.zeros(n), MAX_RANGE,
                               range_noise=0.03))
    assert np.all(out[::2] == MAX_RANGE)  # a miss stays a miss
    assert abs(np.std(out[1::2]) - 0.03) < 0.002 and abs(np.mean(out[1::2]) - 8.0) < 0.002


def test_mixed_pixels_fall_between_an_edge_and_what_lies_behind():
    # Beams 0-2 on an object at 5 m, 3-5 on a wall at 9 m, 6-7 on nothing, 8-9 at 9.2 m.
    base = np.array([5, 5, 5, 9, 9, 9, MAX_RANGE, MAX_RANGE, 9.2, 9.2], np.float32)
    outs = np.stack([np.asarray(imperfect(jax.random.PRNGKey(s), jnp.asarray(base),
                                          jnp.zeros(10), MAX_RANGE, p_mixed=1.0))
                     for s in range(50)])
    edge = outs[:, 2]
    assert np.all((edge >= 5.0) & (edge <= 9.0)) and np.std(edge) > 0.5
    # Not at an edge (behind-neighbour nearer than edge_gap, or beyond is max range): unchanged.
    np.testing.assert_array_equal(outs[:, [0, 1, 3, 4, 5, 6, 7, 8, 9]],
                                  np.broadcast_to(base[[0, 1, 3, 4, 5, 6, 7, 8, 9]], (50, 9)))
