"""Invariants of the static-sensor junction simulator (sims.intersection, thesis 4.2.3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import geometry
from sims import intersection as it

PARAMS = it.IntersectionParams()
# A coarser grid (same 20 x 20 m) and shorter sequences keep the file fast; one compile serves all.
CFG = it.IntersectionConfig(grid_size=50, cell_size=0.4, seq_len=32, burn_in_steps=160)
N_SEQ = 6


@pytest.fixture(scope="module")
def keys():
    return it.dataset_keys(0, "train", N_SEQ)


@pytest.fixture(scope="module")
def batch(keys):
    return jax.tree.map(np.asarray, it.sample_batch(keys, CFG, PARAMS))


@pytest.fixture(scope="module")
def ideal_batch(keys):
    return jax.tree.map(np.asarray, it.sample_batch(keys, CFG, it.IntersectionParams.ideal()))


def test_defaults_are_the_thesis_sensor_and_grid():
    cfg = it.IntersectionConfig()
    assert cfg.grid.shape == (100, 100) and cfg.cell_size == 0.2 and cfg.seq_len == 40
    assert cfg.lidar.n_beams == 1081 and np.isclose(np.degrees(cfg.lidar.step_rad), 0.25)
    assert PARAMS.max_range == 30.0 and PARAMS.dt == 0.125
    assert list(np.bincount(cfg.kinds)) == [cfg.max_pedestrians, cfg.max_cyclists, cfg.max_cars,
                                            cfg.max_buses]


def test_shapes_and_dtypes(batch):
    b, t, n, g = N_SEQ, CFG.seq_len, CFG.n_agents, CFG.grid_size
    for name in ("visibility", "occupancy", "unoccluded", "dynamic"):
        arr = getattr(batch, name)
        assert arr.shape == (b, t, g, g) and arr.dtype == np.float32, name
        assert set(np.unique(arr)) <= {0.0, 1.0}, name
    assert batch.classes.shape == (b, t, g, g) and batch.classes.dtype == np.int32
    assert batch.agent_xy.shape == (b, t, n, 2) and batch.agent_speed.shape == (b, t, n)
    assert batch.agent_valid.dtype == bool and batch.ns_green.shape == (b, t)
    np.testing.assert_array_equal(batch.agent_kind[0], CFG.kinds)


def test_same_key_same_sequence_and_keys_differ(keys, batch):
    again = jax.tree.map(np.asarray, it.sample_batch(keys, CFG, PARAMS))
    for a, b in zip(jax.tree.leaves(batch), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(batch.occupancy[0], batch.occupancy[1])
    assert not np.array_equal(batch.agent_xy[0], batch.agent_xy[1])


def test_dataset_keys_splits_never_share():
    splits = [np.asarray(it.dataset_keys(3, s, 300)) for s in ("train", "val", "test")]
    assert len({tuple(k) for k in np.concatenate(splits)}) == 900
    np.testing.assert_array_equal(it.dataset_keys(3, "val", 5), splits[1][:5])
    assert not np.array_equal(it.dataset_keys(4, "train", 5), splits[0][:5])
    with pytest.raises(ValueError):
        it.dataset_keys(0, "validation", 1)


def test_labels_consistent_with_occupancy(batch):
    occupied_truth = batch.unoccluded == 1
    np.testing.assert_array_equal(batch.classes > it.BACKGROUND, occupied_truth)
    assert batch.classes.min() >= it.BACKGROUND and batch.classes.max() <= it.VEHICLE
    dyn = batch.dynamic == 1
    assert np.all(occupied_truth[dyn]) and np.all(batch.classes[dyn] >= it.PEDESTRIAN)
    assert np.all(batch.occupancy <= batch.visibility)  # a return is always seen
    # Temporarily static agents exist: agent cells that are not dynamic.
    assert np.any((batch.classes >= it.PEDESTRIAN) & ~dyn)


def test_moving_agents_cells_are_dynamic(batch):
    ij = np.round(np.asarray(geometry.points_to_cells(CFG.grid, batch.agent_xy))).astype(int)
    inside = np.all((ij >= 0) & (ij < CFG.grid_size), -1)
    moving = batch.agent_valid & (batch.agent_speed > PARAMS.moving_speed) & inside
    b, t, n = np.nonzero(moving)
    assert len(b) > 50
    assert np.all(batch.dynamic[b, t, ij[b, t, n, 0], ij[b, t, n, 1]] == 1)


def _dilate(target):
    """One-cell (3 x 3) dilation over the last two axes."""
    h, w = target.shape[-2:]
    padded = np.pad(target, [(0, 0)] * (target.ndim - 2) + [(1, 1), (1, 1)])
    return np.max([padded[..., i:i + h, j:j + w] for i in range(3) for j in range(3)], 0)


def test_observed_returns_lie_on_objects(batch, ideal_batch):
    def rates(b):
        hits = b.occupancy == 1
        free = (b.visibility == 1) & ~hits
        assert hits.sum() > 1000
        return (_dilate(b.unoccluded)[hits] == 1).mean(), (b.unoccluded[free] == 1).mean()
    on, through = rates(ideal_batch)
    # An ideal laser: every return's cell is on an object or on its one-cell rim (a surface
    # point's cell may have its centre just outside), free space where there is none.
    assert on >= 0.99 and through < 0.03
    # The real one adds mixed returns in the air and dropouts that see "through" vehicles.
    on_real, through_real = rates(batch)
    assert 0.95 <= on_real < on and through < through_real < 0.08


def test_ideal_params_draw_no_artefacts_and_the_default_laser_does():
    state = jax.jit(it.init, static_argnums=1)(jax.random.PRNGKey(3), CFG,
                                               it.IntersectionParams.ideal())
    advance = jax.jit(it._advance, static_argnums=2)  # one compile instead of op-by-op dispatch
    for _ in range(3):
        state = advance(jax.random.PRNGKey(4), state, CFG, it.IntersectionParams.ideal())
    observe = jax.jit(it.observe, static_argnums=1)
    key = jax.random.PRNGKey(5)
    ideal = it.IntersectionParams.ideal()
    np.testing.assert_array_equal(np.asarray(observe(state, CFG, ideal, key).occupancy),
                                  np.asarray(observe(state, CFG, ideal).occupancy))
    ideal_laser = PARAMS.replace(range_noise=0.0, drop_vehicle=0.0, drop_other=0.0, p_mixed=0.0)
    real, clean = observe(state, CFG, PARAMS, key), observe(state, CFG, ideal_laser, key)
    assert not np.array_equal(np.asarray(real.occupancy), np.asarray(clean.occupancy))
    np.testing.assert_array_equal(np.asarray(real.unoccluded), np.asarray(clean.unoccluded))


def test_agent_sizes_vary_within_their_class_ranges():
    routes = jax.vmap(lambda k: it._sample_routes(k, CFG, PARAMS))(
        jax.random.split(jax.random.PRNGKey(6), 40))
    length, width = np.asarray(routes.length), np.asarray(routes.width)
    for k in range(4):
        sel = np.broadcast_to(CFG.kinds == k, length.shape)
        lo = PARAMS.length[k] - PARAMS.length_spread[k]
        hi = PARAMS.length[k] + PARAMS.length_spread[k]
        assert lo - 1e-6 <= length[sel].min() and length[sel].max() <= hi + 1e-6, k
        assert length[sel].max() - length[sel].min() > PARAMS.length_spread[k], k  # spread used
        if k != it.PED:
            assert np.all(np.abs(width[sel] - PARAMS.width[k]) <= PARAMS.width_spread[k] + 1e-6)
    ped = np.broadcast_to(CFG.kinds == it.PED, length.shape)
    np.testing.assert_array_equal(length[ped], width[ped])  # a circle
    # The ideal junction: one size per class.
    ideal = it.IntersectionParams.ideal()
    r = it._sample_routes(jax.random.PRNGKey(6), CFG, ideal)
    np.testing.assert_allclose(np.asarray(r.length), np.asarray(ideal.length)[CFG.kinds])


def test_some_pedestrians_run_and_some_cyclists_dawdle():
    routes = jax.vmap(lambda k: it._sample_routes(k, CFG, PARAMS))(
        jax.random.split(jax.random.PRNGKey(7), 100))
    v = np.asarray(routes.v_des)
    ped = v[:, CFG.kinds == it.PED]
    running = ped >= PARAMS.run_min
    assert abs(running.mean() - PARAMS.ped_p_run) < 0.03
    assert np.all(ped[running] <= PARAMS.run_max) and np.all(ped[~running] <= PARAMS.speed_max[0])
    cyc = v[:, CFG.kinds == it.CYC]
    assert cyc.min() < PARAMS.run_max  # a slow cyclist is no faster than a runner


def test_nothing_visible_outside_the_field_of_view_and_the_shadows_are_unobserved(batch):
    """The 270 deg fan leaves the back unobserved; returns cast shadows (the free/occupied rule
    beam by beam is tested against a reference in tests/test_scan.py)."""
    xy = geometry.cell_centres(CFG.grid)
    lidar = CFG.lidar
    beam = np.round((np.arctan2(xy[..., 1], xy[..., 0]) - lidar.first_rad) / lidar.step_rad)
    outside = (beam < 0) | (beam > lidar.n_beams - 1)
    assert outside.sum() > 100
    assert np.all(batch.visibility[..., outside] == 0)
    inside = ~outside & (np.hypot(xy[..., 0], xy[..., 1]) > 2 * CFG.cell_size)
    unobserved = (batch.visibility == 0)[..., inside].mean()
    assert 0.02 < unobserved < 0.9


def test_every_class_occurs_and_frame_zero_is_busy(batch):
    counts = np.bincount(batch.classes.ravel(), minlength=5)
    assert np.all(counts > 0), counts
    first = batch.classes[:, 0]
    assert np.all(np.any(first >= it.PEDESTRIAN, axis=(1, 2)))  # burn-in filled the junction
    assert np.all(np.any(batch.dynamic[:, 0] == 1, axis=(1, 2)))


def test_agents_move_at_their_speeds(batch):
    step = np.linalg.norm(np.diff(batch.agent_xy, axis=1), axis=-1) / PARAMS.dt  # (B, T-1, N)
    speed = batch.agent_speed[:, 1:]
    same = batch.agent_valid[:, 1:] & batch.agent_valid[:, :-1] & (step < 20.0)  # no respawn
    err = step[same] - speed[same]
    assert np.all(err < 0.05)  # a chord never beats the path
    assert np.mean(np.abs(err) < 0.1) > 0.95
    kind = np.broadcast_to(CFG.kinds, speed.shape)[same]
    for k in range(4):
        v = speed[same][kind == k]
        top = max(PARAMS.speed_max[k], PARAMS.run_max) if k == it.PED else PARAMS.speed_max[k]
        assert v.max() <= top + 1e-3
        # Desired speeds are reached (the few buses of 6 short sequences brake for turns,
        # signals and queues; they must at least move).
        assert v.max() >= (PARAMS.speed_min[k] if k != it.BUS else 2.5), k
    walking = speed[same][(kind == it.PED) & (speed[same] > 1.0)]
    assert 1.25 < np.median(walking) < 1.55


def test_agents_stop_and_start(batch):
    """Some agent stands still (signal, yielding or a pause) and later moves on, in one visit."""
    v, valid = batch.agent_speed, batch.agent_valid
    restarted = 0
    for b, n in zip(*np.nonzero(np.any(valid & (v < 0.05), axis=1))):
        t0 = np.argmax(valid[b, :, n] & (v[b, :, n] < 0.05))
        present = np.cumprod(valid[b, t0:, n]).astype(bool)  # until it leaves
        restarted += np.any(present & (v[b, t0:, n] > 0.5))
    assert restarted >= 2


def test_vehicles_turn(batch):
    """Headings of vehicle-like agents change on the junction arcs (not only straight runs)."""
    turn = np.abs(np.asarray(geometry.wrap_angle(np.diff(batch.agent_heading, axis=1))))
    same = batch.agent_valid[:, 1:] & batch.agent_valid[:, :-1]
    rect = np.broadcast_to(CFG.kinds != it.PED, turn.shape)
    assert np.any(same & rect & (turn > 0.02) & (turn < 0.5))


def _route(q, sigma, offset, turn_at, radius, entry=30.0):
    """A one-slot `Route`."""
    f = lambda x: jnp.asarray([x], jnp.float32)  # noqa: E731
    return it.Route(q=jnp.asarray([q], jnp.int32), sigma=f(sigma), mirror=f(1.0), offset=f(offset),
                    turn_at=f(turn_at), radius=f(radius), entry=f(entry), v_des=f(1.0),
                    length=f(4.5), width=f(1.8))


@pytest.mark.parametrize("q,sigma,start,end,end_heading", [
    (0, 0.0, (-30.0, -1.75), (30.0, -1.75), 0.0),  # north, keeping left
    (0, 1.0, (-30.0, -1.75), (1.75, 30.0), np.pi / 2),  # right turn: east, north lane
    (0, -1.0, (-30.0, -1.75), (-1.75, -30.0), -np.pi / 2),  # left turn: west, south lane
    (1, 0.0, (1.75, -30.0), (1.75, 30.0), np.pi / 2),  # from the west, eastbound lane north
])
def test_route_end_points(q, sigma, start, end, end_heading):
    """Hand-checked UK left-hand routes of a car (lane 1.75 m, box edge 3.75 m)."""
    h, o = 3.75, 1.75
    turn_at = h + 2.0 if sigma < 0 else h
    r = _route(q, sigma, o, turn_at, turn_at + sigma * o)
    approach, _, total = (float(x[0]) for x in it.route_lengths(r))
    xy, _ = it.route_pose(r, jnp.asarray([0.0]))
    np.testing.assert_allclose(xy[0], start, atol=1e-4)
    xy, heading = it.route_pose(r, jnp.asarray([total]))
    np.testing.assert_allclose(xy[0], end, atol=1e-4)
    np.testing.assert_allclose(np.cos(heading[0] - end_heading), 1.0, atol=1e-6)
    if sigma != 0:  # the mid-turn point lies on the arc of the route's radius
        mid, _ = it.route_pose(r, jnp.asarray([approach + float(r.radius[0]) * np.pi / 4]))
        centre = np.array([-turn_at, -o + sigma * float(r.radius[0])])
        rot = np.asarray(geometry.rotation(q * np.pi / 2))
        np.testing.assert_allclose(np.linalg.norm(mid[0] - rot @ centre), r.radius[0], rtol=1e-5)


def _only(state, slots, routes):
    """`state` with only `slots` active, each on the given straight route and distance."""
    r, s = state.route, jnp.zeros_like(state.s)
    active = jnp.zeros_like(state.active)
    for slot, (q, mirror, offset, x) in zip(slots, routes):
        r = r.replace(q=r.q.at[slot].set(q), sigma=r.sigma.at[slot].set(0.0),
                      mirror=r.mirror.at[slot].set(mirror), offset=r.offset.at[slot].set(offset))
        s = s.at[slot].set(r.entry[slot] + x)  # straight north: position x along the road
        active = active.at[slot].set(True)
    return state.replace(route=r, s=s, active=active, v=jnp.zeros_like(state.v))


def test_bus_occludes_pedestrian():
    """A bus in the near lane hides a pedestrian on the far pavement from the sensor."""
    state = it.init(jax.random.PRNGKey(1), CFG, PARAMS)
    bus = int(np.argmax(CFG.kinds == it.BUS))
    sx = float(it.sensor_pose(PARAMS)[0])  # the pedestrian stands level with the sensor, east
    ped_only = _only(state, [0], [(0, -1.0, 5.5, sx)])
    both = _only(state, [0, bus], [(0, -1.0, 5.5, sx), (0, 1.0, PARAMS.vehicle_offset, sx)])
    xy, _ = it.route_pose(both.route, both.s)
    np.testing.assert_allclose(xy[np.array([0, bus])], [[sx, 5.5], [sx, -1.75]], atol=1e-5)
    observe = jax.jit(it.observe, static_argnums=1)
    alone, hidden = observe(ped_only, CFG, PARAMS), observe(both, CFG, PARAMS)
    ped_cells = np.asarray(hidden.classes) == it.PEDESTRIAN
    assert ped_cells.sum() >= 3
    np.testing.assert_array_equal(np.asarray(alone.classes) == it.PEDESTRIAN, ped_cells)
    assert np.asarray(alone.occupancy)[ped_cells].sum() >= 1  # seen without the bus
    assert np.all(np.asarray(hidden.visibility)[ped_cells] == 0)  # hidden behind it
    assert np.all(np.asarray(hidden.unoccluded)[ped_cells] == 1)
    bus_cells = np.asarray(hidden.classes) == it.VEHICLE
    assert np.asarray(hidden.occupancy)[bus_cells].sum() >= 3
    assert np.asarray(hidden.visibility).sum() < np.asarray(alone.visibility).sum()
