"""dtrack.scan: golden cells, REP-117 values, angular order, off-centre sensor cells, mounting,
no lost returns against a per-beam reference, and point-cloud binning."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import scan, se2
from dtrack.grid import GridConfig, cell_centres

GRID = GridConfig(21, 21, 0.5)  # sensor at cell (10, 10)
CFG = scan.ScanConfig.uniform(721, 360.0, range_max=4.0)  # 0.5 deg beams


def _ranges(value=np.inf):
    return np.full(CFG.n_beams, value, np.float32)


def _beam(cfg, bearing):
    return int(np.argmin(np.abs(np.asarray(se2.wrap_angle(cfg.angles - bearing)))))


def _raster(cfg, grid, r):
    vis, occ = scan.rasterise(cfg, grid, jnp.asarray(r))
    return np.asarray(vis), np.asarray(occ)


def test_no_return_is_free_up_to_range_max():
    vis, occ = _raster(CFG, GRID, _ranges())
    xy = cell_centres(GRID)
    dist = np.hypot(xy[..., 0], xy[..., 1])
    assert occ.sum() == 0
    np.testing.assert_array_equal(vis, (dist < 4.0).astype(np.float32))


def test_return_ahead_occupies_its_cell_and_hides_the_cells_behind():
    r = _ranges()
    k = _beam(CFG, 0.0)
    r[k] = 3.0  # 6 cells ahead of the sensor: row 10 - 6 = 4
    vis, occ = _raster(CFG, GRID, r)
    assert occ.sum() == 1 and occ[4, 10] == 1 and vis[4, 10] == 1
    assert np.all(vis[5:10, 10] == 1)  # the ray before it: free and visible
    assert vis[3, 10] == 0 and vis[2, 10] == 0  # behind it: unobserved


@pytest.mark.parametrize("value", [np.nan, -np.inf, 4.5, 0.01])
def test_invalid_readings_observe_nothing(value):
    cfg = scan.ScanConfig.uniform(721, 360.0, range_min=0.05, range_max=4.0)
    r = _ranges()
    k = _beam(cfg, 0.0)
    r[k - 3:k + 4] = value  # NaN, too close, beyond range_max, below range_min
    vis, occ = _raster(cfg, GRID, r)
    assert occ.sum() == 0
    assert np.all(vis[1:8, 10] == 0)  # cells ahead whose nearest beam is invalid
    assert vis[10, 10] == 1  # the laser's own cell stays visible


def test_either_angular_order_gives_the_same_grids():
    rng = np.random.default_rng(0)
    r = rng.uniform(0.5, 5.0, CFG.n_beams).astype(np.float32)
    r[rng.random(CFG.n_beams) < 0.2] = np.inf
    rev = scan.ScanConfig(CFG.n_beams, float(CFG.angles[-1]), -CFG.angle_increment,
                          CFG.range_min, CFG.range_max)
    a, b = _raster(CFG, GRID, r), _raster(rev, GRID, r[::-1].copy())
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_ros_scan_left_lands_on_the_grid_left():
    """REP-103 bearing +90 deg (counter-clockwise) is the robot's left: smaller columns."""
    cfg = scan.ScanConfig.from_ros(181, -math.pi / 2, math.pi / 180, 0.0, 4.0)
    r = np.full(181, np.inf, np.float32)
    r[180] = 2.0  # ROS angle_min + 180 deg = +90 deg
    vis, occ = _raster(cfg, GRID, r)
    assert np.argwhere(occ).tolist() == [[10, 6]]


def test_off_centre_sensor_cell_and_mounting():
    grid = GridConfig(20, 11, 1.0, origin=(19.0, 5.0))  # sensor on the bottom row
    cfg = scan.ScanConfig.uniform(1441, 360.0, range_max=30.0)
    r = np.full(1441, np.inf, np.float32)
    r[_beam(cfg, 0.0)] = 7.0
    assert np.argwhere(_raster(cfg, grid, r)[1]).tolist() == [[12, 5]]
    mounted = scan.ScanConfig.uniform(1441, 360.0, range_max=30.0, mount=(2.0, 1.0, math.pi / 2))
    r = np.full(1441, np.inf, np.float32)
    r[_beam(mounted, 0.0)] = 3.0  # the laser looks right (yaw +90 deg clockwise)
    vis, occ = _raster(mounted, grid, r)
    assert np.argwhere(occ).tolist() == [[17, 9]]  # (x, y) = (2, 1 + 3)
    assert vis[17, 6] == 1  # the laser's own cell (x 2, y 1)


def _reference_occupancy(cfg, grid, r):
    """Per-beam loop: the cell holding each valid return's end point."""
    occ = np.zeros(grid.shape, np.float32)
    c_i, c_j = grid.centre
    for a, rk in zip(cfg.angles.astype(np.float64), r):
        if not (cfg.range_min <= rk <= cfg.range_max):
            continue
        x, y = np.asarray(se2.to_parent(np.asarray(cfg.mount), np.array([rk * np.cos(a),
                                                                         rk * np.sin(a)])))
        i, j = int(np.floor(c_i - x / grid.cell_size + 0.5)), int(np.floor(c_j + y /
                                                                         grid.cell_size + 0.5))
        if 0 <= i < grid.height and 0 <= j < grid.width:
            occ[i, j] = 1
    return occ


def test_every_return_is_kept_and_occupied_cells_are_visible():
    rng = np.random.default_rng(1)
    cfg = scan.ScanConfig.uniform(1081, 270.0, range_max=6.0, mount=(0.3, -0.2, 0.1))
    grid = GridConfig(30, 24, 0.4, origin=(20.0, 11.5))
    r = rng.uniform(0.2, 7.0, (4, cfg.n_beams)).astype(np.float32)
    vis, occ = jax.vmap(lambda x: scan.rasterise(cfg, grid, x))(jnp.asarray(r))
    for b in range(4):
        np.testing.assert_array_equal(np.asarray(occ[b]), _reference_occupancy(cfg, grid, r[b]))
    assert np.all(np.asarray(vis)[np.asarray(occ) > 0] == 1)
    stacked = scan.grids(cfg, grid, r)
    np.testing.assert_array_equal(np.asarray(stacked[..., 0]), np.asarray(vis))


def test_rasterise_is_jittable_and_rejects_a_wrong_beam_count():
    fn = jax.jit(lambda r: scan.rasterise(CFG, GRID, r))
    a = fn(jnp.asarray(_ranges(2.0)))
    b = scan.rasterise(CFG, GRID, _ranges(2.0))
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    with pytest.raises(ValueError, match=r"ranges must have shape \(721,\)"):
        scan.rasterise(CFG, GRID, np.zeros(720, np.float32))


def test_labels_follow_the_returns():
    r = _ranges()
    labels = np.full(CFG.n_beams, -1, np.int32)
    k = _beam(CFG, 0.0)
    r[k], labels[k] = 3.0, 2
    lab = np.asarray(scan.rasterise_labels(CFG, GRID, r, labels))
    assert lab[4, 10] == 2 and (lab >= 0).sum() == 1


def test_point_cloud_keeps_the_nearest_point_in_the_height_band():
    cfg = scan.ScanConfig.uniform(361, 360.0, range_max=20.0)
    k = _beam(cfg, 0.0)
    points = np.array([[5.0, 0.0, 1.0],    # in band, ahead
                       [4.0, 0.0, 2.0],    # nearer but above the band
                       [6.0, 0.0, 0.8],    # in band, further
                       [0.0, 3.0, 1.2],    # in band, to the right
                       [np.nan, 0.0, 1.0]], np.float32)
    r = np.asarray(scan.scan_from_points(cfg, points, z_min=0.6, z_max=1.5))
    assert r[k] == pytest.approx(5.0)
    assert r[_beam(cfg, math.pi / 2)] == pytest.approx(3.0)
    assert np.isinf(r).sum() == cfg.n_beams - 2
    masked = scan.scan_from_points(cfg, points, valid=np.array([0, 1, 1, 1, 1], bool))
    assert float(masked[k]) == pytest.approx(6.0)


def test_bad_configs_name_the_field():
    with pytest.raises(ValueError, match="range_min < range_max"):
        scan.ScanConfig.uniform(10, 90.0, range_min=5.0, range_max=1.0)
    with pytest.raises(ValueError, match="more than 360"):
        scan.ScanConfig(100, 0.0, 0.1)
    with pytest.raises(ValueError, match="mount"):
        scan.ScanConfig.uniform(10, 90.0, mount=(0.0, np.nan, 0.0))
