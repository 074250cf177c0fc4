"""The crossing world: moving objects really cross the robot's region, none can hit the robot
before it can move, swept collisions on hand-checked cases, the oracle's future against the
simulator's own next frames, and the scripted rollout's ego-motion."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import crossing as cr

CFG = cr.CrossingConfig(grid_size=25, n_beams=90, seq_len=6, max_static=2, max_dynamic=4)
PARAMS = cr.CrossingParams()


@pytest.fixture(scope="module")
def states():
    keys = cr.dataset_keys(0, "episodes", 32)
    return jax.jit(jax.vmap(lambda k: cr.init(k, CFG, PARAMS)))(keys)


def test_every_dynamic_object_crosses_the_robot_region(states):
    t = np.linspace(0.0, PARAMS.cross_time_max, 501)
    vel = np.asarray(states.obj_vel)[:, :, None]
    pos = np.asarray(states.obj_pos)[:, :, None] + vel * t[:, None]
    inside = ((pos[..., 0] >= PARAMS.start_x) & (pos[..., 0] <= PARAMS.goal_x)
              & (np.abs(pos[..., 1]) <= PARAMS.region_half_width)).any(-1)  # (B, N)
    dyn = np.asarray(states.obj_dynamic)
    assert dyn.sum() >= 32 * PARAMS.n_dynamic_min * 0.9
    assert inside[dyn].all()
    assert not np.asarray(states.obj_dynamic)[:, CFG.max_dynamic:].any()  # static slots


def test_no_object_reaches_a_still_robot_in_its_first_three_steps(states):
    start = np.asarray(states.pose)[:, None, :2]
    clear = PARAMS.object_radius + PARAMS.robot_radius
    for n in range(4):
        pos = np.asarray(states.obj_pos) + n * np.asarray(states.obj_vel)
        d = np.linalg.norm(pos - start, axis=-1)
        assert (d[np.asarray(states.obj_valid)] > clear).all()


def test_swept_collision_golden_cases():
    valid = jnp.array([True])
    # head-on: the endpoints are 1 apart before and after, but the discs meet mid-step
    assert cr.swept_collision(jnp.zeros(2), jnp.array([1.0, 0.0]), jnp.array([[1.0, 0.0]]),
                              jnp.array([[0.0, 0.0]]), valid, 0.5)
    # moving side by side 2 apart never touch
    assert not cr.swept_collision(jnp.zeros(2), jnp.array([1.0, 0.0]), jnp.array([[0.0, 2.0]]),
                                  jnp.array([[1.0, 2.0]]), valid, 1.9)
    # a crossing just behind the robot: the gap (0.4 - s, s - 0.5) is smallest at s = 0.45,
    # 0.05 sqrt(2) = 0.0707, though both endpoints are 0.64 apart
    p1 = jnp.array([1.0, 0.0])
    c0, c1 = jnp.array([[0.4, -0.5]]), jnp.array([[0.4, 0.5]])
    assert cr.swept_collision(jnp.zeros(2), p1, c0, c1, valid, 0.075)
    assert not cr.swept_collision(jnp.zeros(2), p1, c0, c1, valid, 0.065)
    assert not cr.swept_collision(jnp.zeros(2), p1, c0, c1, jnp.array([False]), 5.0)


def test_oracle_future_equals_the_next_frames_of_a_still_robot(states):
    state = jax.tree.map(lambda x: x[3], states)
    future = np.asarray(cr.future_occupancy(state, CFG, PARAMS, 3))
    s = state
    still = jax.jit(lambda s: cr.step(s, jnp.zeros(2), CFG, PARAMS))
    for n in range(3):
        s, frame, _, _ = still(s)
        np.testing.assert_array_equal(future[n], np.asarray(frame.unoccluded))


def test_rollout_ego_is_the_lattice_move_and_frames_are_binary():
    seq = cr.sample_batch(cr.dataset_keys(1, "train", 2), CFG, PARAMS)
    ego = np.asarray(seq.ego)
    assert ego.shape == (2, CFG.seq_len, 3)
    np.testing.assert_array_equal(ego[:, 0], 0)
    assert set(np.unique(ego[:, 1:, :2])) <= {-1.0, 0.0, 1.0}
    np.testing.assert_array_equal(ego[..., 2], 0)
    poses = np.asarray(seq.poses)
    np.testing.assert_allclose(np.diff(poses[..., :2], axis=1), ego[:, 1:, :2], atol=1e-6)
    vis, occ = np.asarray(seq.visibility), np.asarray(seq.occupancy)
    assert set(np.unique(vis)) <= {0.0, 1.0} and (occ <= vis).all() and occ.sum() > 0


def test_episode_reaches_goal_when_driven_straight_in_an_empty_world():
    empty = PARAMS.replace(n_static_min=0, n_static_max=0, n_dynamic_min=0, n_dynamic_max=0,
                           lateral_jitter=0.0)
    ep = cr.Episode(jax.random.PRNGKey(0), CFG, empty, horizon=2)
    first = ep.reset()
    np.testing.assert_allclose(first.goal, [16.0, 0.0], atol=1e-5)
    assert first.obs.shape == (25, 25, 2) and first.future.shape == (2, 25, 25)
    for _ in range(15):
        last = ep.step(np.array([1.0, 0.0]))
        assert not last.collided
    assert last.reached and np.allclose(last.goal, [1.0, 0.0], atol=1e-5)
    with pytest.raises(ValueError, match="move must be"):
        ep.step(np.array([np.nan, 0.0]))
