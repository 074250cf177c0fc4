"""Property-based bad inputs for the public API: the filter, the training loop, the GP and the
loaders (recorded logs, bundles). Every bad input must end as an error naming the argument or
file, or be handled (a correct result, a warning); none may crash inside a library or give a
silent wrong result. Hypothesis is derandomised and the shapes are fixed, so nothing recompiles
per example. Every case goes to the fault ledger (tests/faultlib.py).
"""
import gzip
import pathlib
import shutil
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import faultlib
import gpenv
from dtrack import bundle, train
from dtrack import filter as dt
from dtrack.configs import with_features
from dtrack.recording import read
from faultlib import expect_error, record

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=25,
                suppress_health_check=[HealthCheck.too_slow,
                                       HealthCheck.function_scoped_fixture])
DATA = pathlib.Path(__file__).resolve().parents[1] / "data"

# ----------------------------------------------------------------------------- the filter
GRID = (6, 6)
CFG = with_features(dt.build("GRU3_VO", grid_shape=GRID, cell_size=1.0), 2, 3)
PARAMS = dt.init_params(jax.random.key(0), CFG)
RNG = np.random.default_rng(0)
VIS = (RNG.random(GRID) > 0.3).astype(np.float32)
OBS = np.stack([VIS, VIS * (RNG.random(GRID) > 0.7)], -1).astype(np.float32)  # (6, 6, 2)
EGO = np.array([0.3, -0.2, 0.05], np.float32)
cells = st.tuples(st.integers(0, GRID[0] - 1), st.integers(0, GRID[1] - 1))


def step(obs=OBS, ego=EGO, params=PARAMS, state=None):
    state = dt.init_state(CFG) if state is None else state
    return dt.step(CFG, params, state, obs, ego)


POISON = [np.nan, np.inf, -np.inf, 1e39, 2.0, -1.0, 1e30, 1.0000002, -1e-6]


@FUZZ
@given(cell=cells, channel=st.integers(0, 1), value=st.sampled_from(POISON),
       float64=st.booleans())
def test_obs_poison_is_named(cell, channel, value, float64):
    obs = OBS.astype(np.float64 if float64 else np.float32)
    obs[(*cell, channel)] = value
    if channel == 0 and obs[(*cell, 1)] > 0 and 0 <= value <= 1:
        return  # not a bad value
    expect_error("filter", f"obs[{cell}, {channel}] = {value!r}", step, obs, names=("obs",))


@FUZZ
@given(cell=cells, seq_step=st.integers(0, 2))
def test_occupancy_on_an_invisible_cell_is_named(cell, seq_step):
    obs = np.broadcast_to(OBS, (3, *OBS.shape)).copy()
    obs[(seq_step, *cell)] = (0.0, 1.0)
    expect_error("filter", f"occupancy on invisible cell {cell} at t={seq_step}", dt.run, CFG,
                 PARAMS, obs, np.zeros((3, 3), np.float32), names=("obs", "invisible"))


@FUZZ
@given(index=st.integers(0, 2), value=st.sampled_from([np.nan, np.inf, -np.inf, 1e39, -1e300]))
def test_ego_poison_is_named_after_the_cast(index, value):
    ego = EGO.astype(np.float64)
    ego[index] = value
    expect_error("filter", f"ego[{index}] = {value!r}", step, ego=ego, names=("ego",))


@FUZZ
@given(dx=st.floats(-1e6, 1e6), dy=st.floats(-1e6, 1e6), dtheta=st.floats(-1e4, 1e4))
def test_huge_finite_motion_is_handled(dx, dy, dtheta):
    """Translations that leave the grid empty the warped state: finite probabilities."""
    state, probs = step(ego=np.array([dx, dy, dtheta], np.float32))
    assert np.isfinite(np.asarray(probs)).all() and 0 <= float(probs.min()) <= 1
    assert all(np.isfinite(np.asarray(h)).all() for h in state)
    record("handled", "filter", f"ego ({dx:.3g}, {dy:.3g}, {dtheta:.3g}) accepted, finite")


REFERENCE = None


@pytest.mark.parametrize("dtype", [np.bool_, np.uint8, np.int32, np.float16, np.float64])
def test_other_real_dtypes_give_the_float32_result(dtype):
    global REFERENCE
    REFERENCE = REFERENCE or step()
    got = step(obs=OBS.astype(dtype), ego=EGO.astype(np.float64 if dtype != np.bool_ else
                                                      np.float32))
    assert faultlib.trees_equal(got, REFERENCE)  # the cast is the only change: bit-identical
    record("handled", "filter", f"obs as {np.dtype(dtype).name}: cast, bit-identical")


def _other_params():
    """Params that are not those of CFG: other kernels, features, a missing or extra leaf."""
    cases = {"params of a 5x5 model": dt.init_params(jax.random.key(0), with_features(CFG, 2, 5)),
             "params of a 3-map model": dt.init_params(jax.random.key(0),
                                                       with_features(CFG, 3, 3))}
    flat = dict(jax.tree_util.tree_flatten_with_path(PARAMS)[0])
    first = next(p for p, x in flat.items() if x.ndim > 1)
    missing = jax.tree_util.tree_map_with_path(lambda p, x: x, PARAMS)
    missing = {k: v for k, v in missing.items() if k != next(iter(PARAMS))}
    cases["a missing leaf"] = missing
    cases["an extra leaf"] = {**PARAMS, "extra": jnp.zeros(3)}
    cases["an integer leaf"] = jax.tree_util.tree_map_with_path(
        lambda p, x: x.astype(jnp.int32) if p == first else x, PARAMS)
    cases["a flattened leaf"] = jax.tree_util.tree_map_with_path(
        lambda p, x: x.reshape(-1) if p == first else x, PARAMS)
    return cases


@pytest.mark.parametrize("name", list(_other_params()))
def test_params_that_do_not_match_the_config_are_named(name):
    params = _other_params()[name]
    expect_error("filter", name, step, params=params, names=("params",))
    expect_error("filter", f"{name} (run)", dt.run, CFG, params, OBS[None],
                 EGO[None], names=("params",))


@pytest.mark.parametrize("name, call, names", [
    ("state of another model", lambda: step(state=dt.init_state(with_features(CFG, 3, 3))),
     ("state",)),
    ("state not a tuple", lambda: step(state=jnp.zeros((*GRID, 2))), ("state",)),
    ("state batched differently", lambda: step(state=dt.init_state(CFG, (2,))), ("state",)),
    ("complex obs", lambda: step(obs=OBS.astype(np.complex64)), ("obs",)),
    ("string obs", lambda: step(obs=np.full((*GRID, 2), "a")), ("obs",)),
    ("obs of another grid", lambda: step(obs=np.zeros((5, 6, 2), np.float32)), ("obs",)),
    ("ego missing", lambda: step(ego=None), ("ego",)),
    ("ego of 2 values", lambda: step(ego=np.zeros(2)), ("ego",)),
    ("predict 0 steps", lambda: dt.predict(CFG, PARAMS, dt.init_state(CFG), 0, np.zeros((0, 3))),
     ("n_steps",)),
    ("predict 2.5 steps", lambda: dt.predict(CFG, PARAMS, dt.init_state(CFG), 2.5),
     ("n_steps",)),
    ("predict '3' steps", lambda: dt.predict(CFG, PARAMS, dt.init_state(CFG), "3"),
     ("n_steps",)),
    ("predict from no state", lambda: dt.predict(CFG, PARAMS, None, 2, np.zeros((2, 3))),
     ("state",)),
    ("a model name for cfg", lambda: dt.step("GRU3_VO", PARAMS, dt.init_state(CFG), OBS, EGO),
     ("cfg",)),
    ("init_state of a negative batch", lambda: dt.init_state(CFG, (-1,)), ("batch_shape",)),
    ("init_state of an int batch", lambda: dt.init_state(CFG, 2), ("batch_shape",)),
    ("init_params of an int key", lambda: dt.init_params(0, CFG), ("key",)),
    ("init_params of two keys", lambda: dt.init_params(jax.random.split(jax.random.key(0)), CFG),
     ("key",)),
    ("a grid of 4.5 cells", lambda: dt.build("GRU3_VO", grid_shape=(4.5, 4)), ("grid_shape",)),
    ("layers of 0 maps", lambda: with_features(CFG, 0, 3), ("features",)),
])
def test_bad_filter_arguments_are_named(name, call, names):
    expect_error("filter", name, call, names=names)


def test_debug_checks_catch_nan_inside_jit():
    """Under jax.jit the inputs are tracers: only the debug checks see their values."""
    state = dt.init_state(CFG)
    plain = jax.jit(lambda o, e: dt.step(CFG, PARAMS, state, o, e)[1])
    bad = OBS.copy()
    bad[0, 0, 1] = np.nan
    assert np.isnan(np.asarray(plain(bad, EGO))).any()  # the documented gap without them
    with dt.debug_checks():
        checked = jax.jit(lambda o, e: dt.step(CFG, PARAMS, state, o, e)[1])
        np.testing.assert_array_equal(checked(OBS, EGO), plain(OBS, EGO))  # same values
        for what, o, e in (("obs", bad, EGO), ("ego", OBS, np.array([np.nan, 0, 0]))):
            expect_error("filter", f"NaN {what} inside jax.jit (debug checks)",
                         lambda: jax.block_until_ready(checked(o, e)), exc=Exception,
                         names=(what, "NaN"))
        # Finite state and params whose decoder sum overflows float32: only outputs show it.
        huge = tuple(h + 3e38 for h in dt.init_state(CFG))
        positive = {**PARAMS, "decoder": {**PARAMS["decoder"],
                                          "w": 10 * jnp.abs(PARAMS["decoder"]["w"])}}
        expect_error("filter", "a state that overflows the decoder (debug checks)", dt.step_logits,
                     CFG, positive, huge, OBS, EGO, exc=FloatingPointError, names=("step",))


# ----------------------------------------------------------------------------- training
BAD_CONFIG = [("steps", 0), ("steps", 2.5), ("batch_size", 0), ("optimizer", "rmsprop"),
              ("learning_rate", -1.0), ("learning_rate", float("nan")),
              ("learning_rate", float("inf")), ("learning_rate", "0.1"), ("grad_clip", 0.0),
              ("grad_clip", float("inf")), ("eval_every", 0), ("patience", 0),
              ("ckpt_every", True), ("log_every", -1), ("seed", -1), ("max_to_keep", 0),
              ("max_loss_ratio", 0.5), ("max_grad_ratio", float("nan"))]


@FUZZ
@given(case=st.sampled_from(BAD_CONFIG))
def test_bad_train_config_names_the_field(case):
    field, value = case
    expect_error("train", f"TrainConfig({field}={value!r})", train.TrainConfig,
                 **{field: value}, names=(f"TrainConfig.{field}",))


def _fit(**kw):
    args = dict(init_params=faultlib.init_params(), loss_fn=faultlib.loss_fn,
                make_batch=faultlib.make_data(), n_train=64, n_val=16,
                cfg=faultlib.train_config(steps=1))
    args.update(kw)
    return train.fit(**args, progress=False)


@pytest.mark.parametrize("name, kwargs, names", [
    ("n_train below the batch", {"n_train": 4}, ("n_train",)),
    ("n_train not an int", {"n_train": 64.0}, ("n_train",)),
    ("negative n_val", {"n_val": -1}, ("n_val",)),
    ("bool n_val", {"n_val": True}, ("n_val",)),
    ("cfg not a TrainConfig", {"cfg": {"steps": 1}}, ("cfg",)),
    ("NaN init params", {"init_params": {"w": jnp.full(3, jnp.nan), "b": jnp.zeros(()),
                                         "pad": jnp.zeros(4)}}, ("init_params['w']",)),
    ("integer init params", {"init_params": {"w": jnp.zeros(3, jnp.int32), "b": jnp.zeros(()),
                                             "pad": jnp.zeros(4)}}, ("init_params['w']",)),
    ("empty init params", {"init_params": {}}, ("init_params",)),
    ("loss_fn not callable", {"loss_fn": None}, ("loss_fn",)),
    ("val_batch_size 0", {"val_batch_size": 0}, ("val_batch_size",)),
])
def test_bad_fit_arguments_are_named(name, kwargs, names):
    expect_error("train", name, _fit, **kwargs, names=names)


def test_nan_in_a_training_batch_names_the_step():
    make_batch = faultlib.make_data()

    def poisoned(split, idx):
        batch = make_batch(split, idx)
        return {**batch, "x": np.where((idx == 3)[:, None], np.nan, batch["x"])}

    expect_error("train", "NaN in a training example", _fit, make_batch=poisoned,
                 cfg=faultlib.train_config(steps=20), exc=FloatingPointError,
                 names=("non-finite training loss at step", "batch_indices"))


# ----------------------------------------------------------------------------- GP
GP_BLOCKS = gpenv.Blocks((2, 1))
GP_X = np.random.default_rng(3).normal(size=(24, 3))
GP_Y = np.sin(GP_X[:, 0]) + 0.1 * GP_X[:, 2]


@FUZZ
@given(row=st.integers(0, 23), col=st.integers(0, 3),
       value=st.sampled_from([np.nan, np.inf, -np.inf, 1e200, -1e180]))
def test_gp_poison_is_named(row, col, value):
    x, y = GP_X.copy(), GP_Y.copy()
    if col == 3:
        y[row], name = value, "y"
    else:
        x[row, col], name = value, "x"
    for fn in (gpenv.fit, lambda *a: gpenv.condition(gpenv.GPParams(np.ones(2), 1.0, 0.1), *a),
               lambda *a: gpenv.log_marginal_likelihood(gpenv.GPParams(np.ones(2), 1.0, 0.1), *a)):
        expect_error("gpenv", f"{name}[{row}] = {value!r}", fn, x, y, GP_BLOCKS, names=(name,))


def _conditioned():
    return gpenv.condition(gpenv.GPParams(np.ones(2), 1.0, 0.1), GP_X, GP_Y, GP_BLOCKS)


@pytest.mark.parametrize("name, call, names", [
    ("fit on zero points", lambda: gpenv.fit(GP_X[:0], GP_Y[:0], GP_BLOCKS), ("x", "2 point")),
    ("fit on one point", lambda: gpenv.fit(GP_X[:1], GP_Y[:1], GP_BLOCKS), ("x", "2 point")),
    ("condition on zero points",
     lambda: gpenv.condition(gpenv.GPParams(np.ones(2), 1.0, 0.1), GP_X[:0], GP_Y[:0], GP_BLOCKS),
     ("x",)),
    ("targets scaled by 1e200", lambda: gpenv.fit(GP_X, GP_Y * 1e200, GP_BLOCKS), ("y",)),
    ("y of another length", lambda: gpenv.fit(GP_X, GP_Y[:-1], GP_BLOCKS), ("y",)),
    ("x of another width", lambda: gpenv.fit(GP_X[:, :2], GP_Y, GP_BLOCKS), ("x",)),
    ("complex x", lambda: gpenv.fit(GP_X.astype(complex), GP_Y, GP_BLOCKS), ("x",)),
    ("restarts 0", lambda: gpenv.fit(GP_X, GP_Y, GP_BLOCKS, restarts=0), ("restarts",)),
    ("max_iter 0", lambda: gpenv.fit(GP_X, GP_Y, GP_BLOCKS, max_iter=0), ("max_iter",)),
    ("gtol NaN", lambda: gpenv.fit(GP_X, GP_Y, GP_BLOCKS, gtol=float("nan")), ("gtol",)),
    ("negative length scale", lambda: gpenv.condition(
        gpenv.GPParams(-np.ones(2), 1.0, 0.1), GP_X, GP_Y, GP_BLOCKS), ("params",)),
    ("NaN signal_std", lambda: gpenv.condition(
        gpenv.GPParams(np.ones(2), np.nan, 0.1), GP_X, GP_Y, GP_BLOCKS), ("params.signal_std",)),
    ("unknown kernel", lambda: gpenv.fit(GP_X, GP_Y, GP_BLOCKS, kernel="rbf"), ("kernel",)),
    ("predict from params, not a fit",
     lambda: gpenv.predict(gpenv.GPParams(np.ones(2), 1.0, 0.1), GP_X), ("fitted",)),
    ("predict at NaN queries", lambda: gpenv.predict(_conditioned(), np.full((2, 3), np.nan)),
     ("xq",)),
    ("predict in batches of 0", lambda: gpenv.predict(_conditioned(), GP_X, batch_size=0),
     ("batch_size",)),
])
def test_bad_gp_arguments_are_named(name, call, names):
    expect_error("gpenv", name, call, names=names)


def test_gp_that_does_not_converge_warns():
    with pytest.warns(gpenv.ConvergenceWarning, match="max_iter=2"):
        fitted = gpenv.fit(GP_X, GP_Y, GP_BLOCKS, restarts=1, max_iter=2)
    assert not fitted.info.converged
    assert all(np.isfinite(np.asarray(v)).all() for v in fitted.params)
    record("handled", "gpenv", "non-converged fit warns, converged=False")


# ----------------------------------------------------------------------------- loaders
@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Small valid files of every format: an .npz recording, CARMEN .log / .log.gz, bags."""
    root = tmp_path_factory.mktemp("logs")
    read(DATA / "carmen" / "intel-corrected.log.gz").slice(0, 20).save(root / "ok.npz")
    lines = gzip.open(DATA / "carmen" / "intel-corrected.log.gz", "rt").read().splitlines()
    text = "\n".join(lines[:400]) + "\n"
    (root / "ok.log").write_text(text)
    with gzip.open(root / "ok.log.gz", "wt") as f:
        f.write(text)
    shutil.copy(DATA / "bags" / "intel_120.bag", root / "ok.bag")
    db3 = next((DATA / "bags" / "intel_120_ros2").glob("*.db3"))
    shutil.copy(db3, root / "ok.db3")
    return root


SUFFIXES = (".npz", ".log", ".log.gz", ".clf", ".bag", ".db3", ".mcap")


@FUZZ
@given(suffix=st.sampled_from(SUFFIXES), blob=st.binary(max_size=3000))
def test_garbage_files_name_the_file(suffix, blob, tmp_path_factory):
    path = tmp_path_factory.mktemp("garbage") / f"bad{suffix}"
    path.write_bytes(blob)
    expect_error("loaders", f"{len(blob)} garbage bytes as {suffix}", read, path,
                 names=(str(path),))


@FUZZ
@given(name=st.sampled_from(["ok.npz", "ok.log.gz", "ok.bag", "ok.db3"]),
       fraction=st.floats(0.0, 0.995))
def test_truncated_files_name_the_file(name, fraction, logs, tmp_path_factory):
    data = (logs / name).read_bytes()
    path = tmp_path_factory.mktemp("cut") / name
    path.write_bytes(data[: int(len(data) * fraction)])
    expect_error("loaders", f"{name} cut at {fraction:.3f}", read, path, names=(str(path),))


@FUZZ
@given(name=st.sampled_from(["ok.npz", "ok.log.gz"]), fraction=st.floats(0.05, 0.95))
def test_flipped_bytes_in_checksummed_files_name_the_file(name, fraction, logs,
                                                          tmp_path_factory):
    """.npz members and gzip streams carry CRC-32s: a flipped byte is caught, not read."""
    data = bytearray((logs / name).read_bytes())
    i = int(len(data) * fraction)
    data[i:i + 4] = bytes(b ^ 0xFF for b in data[i:i + 4])
    path = tmp_path_factory.mktemp("flip") / name
    path.write_bytes(bytes(data))
    try:
        rec = read(path)
    except ValueError as err:
        assert str(path) in str(err)
        record("error", "loaders", f"{name} with bytes flipped at {fraction:.3f}")
        return
    # The flip hit bytes no reader uses (zip padding, a gzip header field): same content.
    assert np.array_equal(rec.ranges, read(logs / name).ranges, equal_nan=True)
    record("handled", "loaders", f"{name} with unused bytes flipped at {fraction:.3f}")


@pytest.mark.parametrize("name, text, names", [
    ("FLASER with a letter in a range", "FLASER 3 1 x 3 0 0 0 0 0 0 1.0 h 1.0\n", ("line 1",)),
    ("FLASER cut short", "FLASER 3 1 2 3 0 0\n", ("line 1", "truncated")),
    ("FLASER with an infinite pose", "FLASER 3 1 2 3 0 0 inf 0 0 0 1.0 h 1.0\n", ("line 1",)),
    ("FLASER of 1 beam", "FLASER 1 1 0 0 0 0 0 0 1.0 h 1.0\n", ("line 1",)),
    ("beam count changes", "FLASER 3 1 2 3 0 0 0 0 0 0 1.0 h 1.0\n"
     "FLASER 4 1 2 3 4 0 0 0 0 0 0 2.0 h 2.0\n", ("line 2",)),
    ("ROBOTLASER1 without counts", "ROBOTLASER1 0 -1.5 3.1 0.01 81 0.1 0 x\n", ("line 1",)),
    ("odometry only", "ODOM 0 0 0 0 0 0 1 h 1\n", ("no FLASER",)),
])
def test_garbled_carmen_lines_name_file_and_line(name, text, names, tmp_path):
    path = tmp_path / "bad.log"
    path.write_text(text)
    expect_error("loaders", name, read, path, names=(str(path), *names))


def test_missing_and_misplaced_logs(tmp_path):
    expect_error("loaders", "missing file", read, tmp_path / "nope.npz",
                 names=("nope.npz",))
    (tmp_path / "dir.npz").mkdir()
    expect_error("loaders", "a folder named .npz", read, tmp_path / "dir.npz",
                 names=("dir.npz",))
    (tmp_path / "ros2").mkdir()
    (tmp_path / "ros2" / "metadata.yaml").write_text("{{{: garbage")
    expect_error("loaders", "ROS 2 folder with garbage metadata.yaml", read, tmp_path / "ros2",
                 names=("ros2",))
    (tmp_path / "notes.txt").write_text("x")
    expect_error("loaders", "unknown log type", read, tmp_path / "notes.txt",
                 names=("notes.txt",))


@pytest.fixture(scope="module")
def saved_bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("bundle") / "ok"
    bundle.save(path, CFG, PARAMS, step_period=0.1)
    return path


@FUZZ
@given(name=st.sampled_from(["params.npz", "bundle.json"]), fraction=st.floats(0.0, 0.99),
       cut=st.booleans())
def test_damaged_bundles_name_the_file(name, fraction, cut, saved_bundle, tmp_path_factory):
    path = tmp_path_factory.mktemp("b") / "bundle"
    shutil.copytree(saved_bundle, path)
    data = bytearray((path / name).read_bytes())
    i = int(len(data) * fraction)
    if cut:
        data = data[:i]
    else:
        data[i:i + 8] = bytes(b ^ 0xFF for b in data[i:i + 8])
    (path / name).write_bytes(bytes(data))
    try:
        loaded = bundle.load(path)
    except ValueError as err:
        assert str(path) in str(err), err
        record("error", "bundle", f"{name} {'cut' if cut else 'flipped'} at {fraction:.2f}")
        return
    # A flip inside a JSON string that stays valid (a name, a note): the arrays still verify.
    assert faultlib.trees_equal(loaded.params, PARAMS)
    record("handled", "bundle", f"{name} flipped at {fraction:.2f} outside the arrays")


def _flip_sweep(data: bytes):
    """Byte flips over the zip headers (first 64 bytes, central directory in the last 256) and
    every 97th byte between: where zipfile's version, flag and size fields live."""
    n = len(data)
    for i in sorted({*range(0, 64, 2), *range(max(n - 256, 0), n, 3), *range(64, n, 97)}):
        flipped = bytearray(data)
        flipped[i] ^= 0xFF
        yield i, bytes(flipped)


def test_every_zip_field_flip_is_named(saved_bundle, logs, tmp_path):
    """Damaged zip version or flags fields make zipfile raise NotImplementedError: named too."""
    for i, data in _flip_sweep((saved_bundle / "params.npz").read_bytes()):
        path = tmp_path / f"b{i}"
        shutil.copytree(saved_bundle, path)
        (path / "params.npz").write_bytes(data)
        try:
            loaded = bundle.load(path)
        except ValueError as err:
            assert str(path) in str(err)
            record("error", "bundle", f"params.npz byte {i} flipped")
            continue
        assert faultlib.trees_equal(loaded.params, PARAMS)  # an unused byte (a timestamp)
        record("handled", "bundle", f"params.npz byte {i} flipped, unused")
    for i, data in _flip_sweep((logs / "ok.npz").read_bytes()):
        path = tmp_path / f"r{i}.npz"
        path.write_bytes(data)
        try:
            rec = read(path)
        except ValueError as err:
            assert str(path) in str(err)
            record("error", "loaders", f".npz recording byte {i} flipped")
            continue
        ref = read(logs / "ok.npz")
        for field in ("times", "ranges", "poses"):
            assert np.array_equal(getattr(rec, field), getattr(ref, field), equal_nan=True)
        record("handled", "loaders", f".npz recording byte {i} flipped, unused")


def test_bundle_of_nan_params_is_refused(tmp_path):
    nan = jax.tree.map(lambda x: x * np.nan, PARAMS)
    expect_error("bundle", "saving NaN params", bundle.save, tmp_path / "b", CFG, nan,
                 step_period=0.1, names=("params", "NaN"))
    expect_error("bundle", "no bundle folder", bundle.load, tmp_path / "none",
                 names=("none",))


def test_warnings_do_not_leak():
    """The fuzzed calls above leave no warning filters changed."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        step()
    assert not caught
