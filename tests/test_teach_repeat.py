"""Renderer geometry, localiser behaviour and route conventions of sims.teach_repeat."""

import numpy as np
import pytest

from sims.teach_repeat import textures
from sims.teach_repeat.appearance import Appearance, prepare_scene, sample_appearance
from sims.teach_repeat.localiser import LocaliserConfig, localise, make_keyframe, match, orb_features
from sims.teach_repeat.park import open_lawn
from sims.teach_repeat.renderer import Camera, render
from sims.teach_repeat.routes import ROUTES, Controller, Route, repeat_poses, sample_route
from sims.teach_repeat.world import add_building

CAM = Camera(320, 240, 250.0, pitch=0.0)
EXACT = LocaliserConfig(n_features=400, disparity_sigma=0.0)


@pytest.fixture(scope="module")
def wall_world():
    """Lawn, sky and one brick building whose south facade (y = 6 m) faces a camera at the origin."""
    rng = np.random.default_rng(3)
    world = open_lawn(rng)
    add_building(world, rng, (0.0, 11.0), (16.0, 10.0), 0.0, 9.0, style=0)
    return world


@pytest.fixture(scope="module")
def still(wall_world):
    """The same appearance for every render: a teach and an unchanged repeat."""
    return prepare_scene(wall_world, Appearance(cloud_cover=0.2, noise_sigma=1.0))


NORTH = np.array([0.0, 0.0, np.pi / 2])


def test_wall_at_known_depth_gives_known_depth_map(still):
    frame = render(still, CAM, NORTH)
    wall = frame.kind == 2  # facade
    assert wall.mean() > 0.3
    np.testing.assert_allclose(frame.depth[wall], 6.0, atol=1e-3)
    # every lawn pixel lies on z = 0: backproject it
    v, u = np.nonzero(frame.kind == 0)
    pts = CAM.backproject(np.stack([u, v], 1).astype(float), frame.depth[v, u], NORTH)
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-3)
    assert np.all(np.isinf(frame.depth[frame.kind == 1]))


def test_landmarks_reproject_to_their_keypoints_in_another_view(still):
    kf = make_keyframe(render(still, CAM, NORTH), CAM, NORTH, 0.0, EXACT, np.random.default_rng(0))
    moved = np.array([0.4, 0.5, np.pi / 2 - 0.03])
    kp, desc = orb_features(render(still, CAM, moved, seed=1).gray, EXACT)
    q, t = match(desc, kf, EXACT)
    assert len(q) > 50
    world_pts = kf.points[t] @ CAM.rotation(NORTH[2]) + CAM.centre(NORTH)
    uv, _ = CAM.project(world_pts, moved)
    assert np.median(np.linalg.norm(uv - kp[q], axis=1)) < 1.0


def test_render_is_deterministic_per_seed(wall_world):
    scene = prepare_scene(wall_world, sample_appearance(np.random.default_rng(5)))
    a, b = render(scene, CAM, NORTH, seed=4), render(scene, CAM, NORTH, seed=4)
    c = render(scene, CAM, NORTH, seed=5)
    np.testing.assert_array_equal(a.image, b.image)
    assert np.any(a.image != c.image)
    again = prepare_scene(wall_world, sample_appearance(np.random.default_rng(5)))
    np.testing.assert_array_equal(render(again, CAM, NORTH, seed=4).image, a.image)


def test_unchanged_repeat_at_zero_offset_localises_with_many_inliers(still):
    kf = make_keyframe(render(still, CAM, NORTH), CAM, NORTH, 0.0, LocaliserConfig(n_features=400),
                       np.random.default_rng(0))
    loc = localise(kf, render(still, CAM, NORTH, seed=9).gray, CAM, LocaliserConfig(n_features=400))
    assert loc.n_inliers > 150
    np.testing.assert_allclose(loc.position, 0.0, atol=0.1)


def test_open_sky_and_grass_give_few_inliers(wall_world):
    scene = prepare_scene(wall_world, Appearance(cloud_cover=0.6))
    south = np.array([0.0, 0.0, -np.pi / 2])  # back to the building: lawn, clouds, far treeline
    kf = make_keyframe(render(scene, CAM, south), CAM, south, 0.0, EXACT, np.random.default_rng(0))
    rep = prepare_scene(scene.world, Appearance(cloud_cover=0.6, cloud_seed=8, gain=1.1))
    assert localise(kf, render(rep, CAM, south + [0.25, 0, 0], seed=2).gray, CAM, EXACT).n_inliers < 20


def test_pnp_recovers_the_lateral_offset(still):
    kf = make_keyframe(render(still, CAM, NORTH), CAM, NORTH, 0.0, EXACT, np.random.default_rng(0))
    right = np.array([0.5, 0.0, np.pi / 2])  # facing north, +x is to the right
    loc = localise(kf, render(still, CAM, right, seed=3).gray, CAM, EXACT)
    assert loc.n_inliers > 50
    assert abs(loc.position[0] - 0.5) < 0.1 and abs(loc.position[2]) < 0.2


def test_routes_have_thesis_lengths_and_right_positive_offsets():
    assert abs(ROUTES["A"].length - 100) < 1 and abs(ROUTES["B"].length - 70) < 1
    east = sample_route(Route("t", (0.0, 0.0, 0.0), ((10.0, 0.0),)))
    pose = east.offset_pose(np.array([5.0]), np.array([1.0]))[0]
    np.testing.assert_allclose(pose, [5.0, -1.0, 0.0], atol=1e-9)  # right of east is south
    circle = sample_route(Route("c", (0.0, 0.0, 0.0), ((np.pi * 5, 1 / 5.0),)))
    np.testing.assert_allclose(circle.xy[-1], [0.0, 10.0], atol=1e-6)  # half a left circle of radius 5
    poses = repeat_poses(east, -0.5, 1.0, Controller(lateral_jitter=0.0, yaw_jitter=0.0), np.random.default_rng(0))
    np.testing.assert_allclose(poses[:, 1], 0.5)


def test_bad_inputs_raise_clear_errors(still):
    with pytest.raises(ValueError, match="pose"):
        render(still, CAM, np.zeros(2))
    with pytest.raises(ValueError, match="cloud_cover"):
        Appearance(cloud_cover=1.5)
    with pytest.raises(ValueError, match="gray"):
        orb_features(np.zeros((10, 10, 3), np.uint8), EXACT)
    with pytest.raises(ValueError, match="octaves"):
        textures.fractal_noise(np.random.default_rng(0), (8, 8), octaves=0)


def test_world_fingerprint_follows_layout_and_cache_key_follows_world():
    from sims.teach_repeat.collect import CollectConfig
    from sims.teach_repeat.world import add_hedge

    def lawn(with_hedge):
        world = open_lawn(np.random.default_rng(5), panorama_width=256)
        if with_hedge:
            add_hedge(world, np.random.default_rng(6), (0.0, 5.0), (4.0, 5.0), height=1.0, ppm=10.0)
        return world

    same, other = lawn(False), lawn(True)
    assert lawn(False).fingerprint() == same.fingerprint() != other.fingerprint()
    cfg = CollectConfig()
    assert cfg.key("A", same) == cfg.key("A", lawn(False)) != cfg.key("A", other)
    assert cfg.key("A", same) != cfg.key("B", same)


def test_cache_key_follows_the_code_and_opencv(monkeypatch):
    """Another renderer/localiser source or OpenCV version never reads a cached route."""
    from sims.teach_repeat import collect

    world = open_lawn(np.random.default_rng(5), panorama_width=256)
    cfg = collect.CollectConfig()
    fp = collect.code_fingerprint()
    assert fp == collect.code_fingerprint() and len(fp) == 12
    before = cfg.key("A", world)
    monkeypatch.setattr(collect, "code_fingerprint", lambda: "edited")
    assert cfg.key("A", world) != before


def test_park_areas_draw_from_their_own_random_streams(monkeypatch):
    """Editing one area's layout leaves the other areas' quads and textures as they were."""
    from sims.teach_repeat import park

    def b_textures(world):
        return {k: v.levels[-1].tobytes() for k, v in world.textures.items() if "B" in k}

    def tagged(area, tag):  # name the textures an area adds after it, to compare them across builds
        def run(world, rng):
            before = set(world.textures)
            area(world, rng)
            for k in set(world.textures) - before:
                world.textures[f"{tag}:{k}"] = world.textures.pop(k)
        return run

    monkeypatch.setattr(park, "_area_b", tagged(park._area_b, "B"))
    base = park.build_park(0, n_far_trees=0, panorama_width=256)
    original_a = park._area_a
    monkeypatch.setattr(park, "_area_a", lambda world, rng: (original_a(world, rng), rng.random(1000)))
    edited = park.build_park(0, n_far_trees=0, panorama_width=256)
    assert b_textures(base) and b_textures(base) == b_textures(edited)
