"""The training loop on a tiny linear regression: learning, determinism, resume, stopping."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import train

W_TRUE = np.array([1.0, -2.0, 0.5], np.float32)


def make_data(n_train=64, n_val=16, val_scale=1.0, seed=0):
    """`make_batch` of y = x . W_TRUE; validation targets are scaled by `val_scale`."""
    rng = np.random.default_rng(seed)
    data = {"train": rng.normal(size=(n_train, 3)).astype(np.float32),
            "val": rng.normal(size=(n_val, 3)).astype(np.float32)}
    scale = {"train": 1.0, "val": val_scale}

    def make_batch(split, indices):
        x = data[split][indices]
        return {"x": x, "y": (x @ W_TRUE * scale[split]).astype(np.float32)}

    return make_batch


def loss_fn(params, batch, key):
    """Squared error with a little key-driven noise, so the per-step keys matter."""
    pred = batch["x"] @ params["w"] + params["b"]
    noise = 1e-3 * jax.random.normal(key, pred.shape)
    err = pred + noise - batch["y"]
    return jnp.mean(err ** 2), {"mae": jnp.mean(jnp.abs(err))}


P0 = {"w": jnp.zeros(3, jnp.float32), "b": jnp.zeros((), jnp.float32)}
CFG = train.TrainConfig(steps=60, batch_size=8, learning_rate=0.1, eval_every=10, patience=None,
                        ckpt_every=20, log_every=5, seed=0)


def assert_trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def trees_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_loss_decreases_and_shapes(capsys):
    cfg = dataclasses.replace(CFG, optimizer="adam", learning_rate=0.05, steps=100)
    result = train.fit(P0, loss_fn, make_data(), 64, 16, cfg, progress=True)
    h = result.history
    np.testing.assert_array_equal(h["train_step"], np.arange(5, 101, 5))
    np.testing.assert_array_equal(h["val_step"], np.arange(10, 101, 10))
    assert set(h) == {"train_step", "train/loss", "train/grad_norm", "train/mae", "val_step",
                      "val/loss"}
    assert h["train/loss"][-1] < 1e-2 * h["train/loss"][0]
    assert h["val/loss"][-1] < 1e-2 * h["val/loss"][0]
    np.testing.assert_allclose(result.params["w"], W_TRUE, atol=0.05)
    assert result.steps_run == 100 and result.resumed_from == 0 and not result.stopped_early
    assert result.best_val == pytest.approx(h["val/loss"].min())
    assert "loss=" in capsys.readouterr().err  # the progress bar shows the running loss


def test_logged_loss_is_the_window_mean():
    per_step = train.fit(P0, loss_fn, make_data(), 64, 0, dataclasses.replace(CFG, log_every=1),
                         progress=False).history
    windows = train.fit(P0, loss_fn, make_data(), 64, 0, CFG, progress=False).history
    np.testing.assert_array_equal(per_step["train_step"], np.arange(1, 61))
    for name in ("train/loss", "train/mae", "train/grad_norm"):
        np.testing.assert_allclose(windows[name], per_step[name].reshape(12, 5).mean(1),
                                   rtol=1e-6)


def test_train_step_compiles_once():
    result = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, progress=False)
    assert result.steps_run == 60
    assert result.traces == {"train_step": 1, "eval_step": 1}
    # The counter itself counts: a new input shape is a new trace.
    double = train.CountingJit(lambda x: 2 * x)
    double(jnp.ones(2)), double(jnp.ones(2)), double(jnp.ones(3))
    assert double.traces == 2


def test_same_seed_same_result_other_seed_differs():
    a = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, progress=False)
    b = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, progress=False)
    c = train.fit(P0, loss_fn, make_data(), 64, 16, dataclasses.replace(CFG, seed=1),
                  progress=False)
    assert_trees_equal(a.state.params, b.state.params)
    np.testing.assert_array_equal(a.history["train/loss"], b.history["train/loss"])
    assert not trees_equal(a.state.params, c.state.params)
    np.testing.assert_array_equal(P0["w"], 0.0)  # the caller's params are not donated


def test_batch_indices_are_epoch_permutations():
    steps_per_epoch = 10 // 3
    epoch0 = np.concatenate([train.batch_indices(5, k, 10, 3) for k in range(1, 4)])
    epoch1 = np.concatenate([train.batch_indices(5, k, 10, 3) for k in range(4, 7)])
    assert len(set(epoch0)) == len(set(epoch1)) == 3 * steps_per_epoch
    assert not np.array_equal(epoch0, epoch1)
    np.testing.assert_array_equal(train.batch_indices(5, 4, 10, 3), epoch1[:3])
    assert not np.array_equal(train.batch_indices(6, 1, 10, 3), epoch0[:3])


def test_checkpoint_round_trip(tmp_path):
    first = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, ckpt_dir=tmp_path, progress=False)
    saved = sorted(int(p.name) for p in tmp_path.iterdir() if p.name.isdigit())
    assert saved == [40, 60]  # max_to_keep=2
    again = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, ckpt_dir=tmp_path, progress=False)
    assert again.resumed_from == 60 and again.traces["train_step"] == 0
    assert_trees_equal(first.state, again.state)
    for key in first.history:
        np.testing.assert_array_equal(first.history[key], again.history[key])


def test_resume_is_bit_identical(tmp_path):
    straight = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, progress=False)
    half = dataclasses.replace(CFG, steps=30)  # not a checkpoint multiple: saved at the end
    first = train.fit(P0, loss_fn, make_data(), 64, 16, half, ckpt_dir=tmp_path, progress=False)
    resumed = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, ckpt_dir=tmp_path, progress=False)
    assert resumed.resumed_from == 30 and resumed.traces["train_step"] == 1
    # The training time counts both calls' loops: the first one's as saved with its checkpoint.
    assert 0 < first.train_time <= first.wall_time
    assert resumed.train_time > first.train_time * 0.999
    assert resumed.train_time - first.train_time <= resumed.wall_time
    assert_trees_equal(straight.state, resumed.state)
    assert_trees_equal(straight.params, resumed.params)
    for key in straight.history:
        np.testing.assert_array_equal(straight.history[key], resumed.history[key])


def test_killed_run_loses_at_most_ckpt_every_steps(tmp_path):
    straight = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, progress=False)
    make_batch, calls = make_data(), []

    def dying_batch(split, indices):
        calls.append(split)
        if calls.count("train") == 33:  # the batch of step 33 (step 1's is made up front)
            raise KeyboardInterrupt
        return make_batch(split, indices)

    with pytest.raises(KeyboardInterrupt):
        train.fit(P0, loss_fn, dying_batch, 64, 16, CFG, ckpt_dir=tmp_path, progress=False)
    resumed = train.fit(P0, loss_fn, make_data(), 64, 16, CFG, ckpt_dir=tmp_path, progress=False)
    assert resumed.resumed_from == 20
    assert_trees_equal(straight.state, resumed.state)


def test_resume_refuses_other_settings(tmp_path):
    train.fit(P0, loss_fn, make_data(), 64, 16, dataclasses.replace(CFG, steps=10),
              ckpt_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="learning_rate"):
        train.fit(P0, loss_fn, make_data(), 64, 16, dataclasses.replace(CFG, learning_rate=0.5),
                  ckpt_dir=tmp_path, progress=False)


def test_early_stopping_returns_best_params():
    # Validation wants w = W_TRUE / 2, which SGD from 0 passes on its way to W_TRUE.
    cfg = dataclasses.replace(CFG, optimizer="sgd", learning_rate=0.05, steps=400, eval_every=4,
                              patience=3)
    result = train.fit(P0, loss_fn, make_data(val_scale=0.5), 64, 16, cfg, progress=False)
    h = result.history
    assert result.stopped_early and result.steps_run < 400
    assert result.best_step == h["val_step"][np.argmin(h["val/loss"])]
    assert result.steps_run == result.best_step + 3 * 4
    assert result.best_val == h["val/loss"].min() < h["val/loss"][-1]
    assert not trees_equal(result.params, result.state.params)
    # The returned params are exactly those of step best_step (validation does not alter training).
    upto_best = train.fit(P0, loss_fn, make_data(), 64, 0,
                          dataclasses.replace(cfg, steps=result.best_step), progress=False)
    assert_trees_equal(result.params, upto_best.params)
    assert upto_best.best_step == result.best_step and np.isnan(upto_best.best_val)


def test_early_stopped_run_stays_stopped_on_resume(tmp_path):
    cfg = dataclasses.replace(CFG, optimizer="sgd", learning_rate=0.05, steps=400, eval_every=4,
                              patience=3)
    first = train.fit(P0, loss_fn, make_data(val_scale=0.5), 64, 16, cfg, ckpt_dir=tmp_path,
                      progress=False)
    again = train.fit(P0, loss_fn, make_data(val_scale=0.5), 64, 16, cfg, ckpt_dir=tmp_path,
                      progress=False)
    assert again.stopped_early and again.steps_run == first.steps_run
    assert_trees_equal(first.params, again.params)


def nan_at_example(example, split="train"):
    make_batch = make_data()

    def poisoned(s, indices):
        batch = make_batch(s, indices)
        if s == split:
            batch["x"] = np.where((indices == example)[:, None], np.nan, batch["x"])
        return batch

    return poisoned


def test_non_finite_loss_names_first_bad_step(tmp_path):
    cfg = dataclasses.replace(CFG, batch_size=1, steps=200, log_every=10, ckpt_every=3)
    bad = next(k for k in range(1, 200) if 5 in train.batch_indices(cfg.seed, k, 16, 1))
    assert bad % 3 and bad % 10  # first seen at a later sync step, where the loss is NaN too
    with pytest.raises(FloatingPointError, match=rf"step {bad}:.*learning_rate.*grad_clip"):
        train.fit(P0, loss_fn, nan_at_example(5), 16, 4, cfg, ckpt_dir=tmp_path, progress=False)
    saved = [int(p.name) for p in tmp_path.iterdir() if p.name.isdigit()]
    assert saved and max(saved) < bad  # nothing after the bad step is checkpointed


def test_diverging_learning_rate_raises():
    cfg = dataclasses.replace(CFG, optimizer="sgd", learning_rate=50.0, steps=500, log_every=100)
    with pytest.raises(FloatingPointError, match="non-finite training loss at step"):
        train.fit(P0, loss_fn, make_data(), 64, 0, cfg, progress=False)


def test_non_finite_validation_loss_raises():
    with pytest.raises(FloatingPointError, match="validation loss at step 10"):
        train.fit(P0, loss_fn, nan_at_example(3, split="val"), 64, 16, CFG, progress=False)


def test_no_validation_returns_last_params():
    result = train.fit(P0, loss_fn, make_data(), 64, 0, CFG, progress=False)
    assert result.history["val_step"].size == 0 and result.best_step == 60
    assert_trees_equal(result.params, result.state.params)


def test_grad_clip_bounds_the_first_step():
    cfg = dataclasses.replace(CFG, optimizer="sgd", learning_rate=1.0, grad_clip=1e-3, steps=1)
    result = train.fit(P0, loss_fn, make_data(), 64, 0, cfg, progress=False)
    step_norm = np.sqrt(sum(np.sum(np.square(x)) for x in jax.tree.leaves(result.params)))
    np.testing.assert_allclose(step_norm, 1e-3, rtol=1e-4)


@pytest.mark.parametrize("field, value", [
    ("batch_size", 0), ("steps", -1), ("optimizer", "rmsprop"), ("learning_rate", 0.0),
    ("learning_rate", float("nan")), ("grad_clip", -1.0), ("eval_every", 1.5),
    ("patience", 0), ("ckpt_every", True), ("log_every", 0), ("seed", -3),
])
def test_config_validation_names_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"TrainConfig\.{field} .*got {value!r}"):
        train.TrainConfig(**{field: value})


def test_fit_argument_validation():
    with pytest.raises(ValueError, match="n_train"):
        train.fit(P0, loss_fn, make_data(), 4, 0, CFG, progress=False)
    with pytest.raises(ValueError, match="aux"):
        train.fit(P0, lambda p, b, k: (loss_fn(p, b, k)[0], {"loss": 0.0}), make_data(), 64, 0,
                  CFG, progress=False)
    with pytest.raises(ValueError, match="scalar"):
        train.fit(P0, lambda p, b, k: (b["x"] @ p["w"], {}), make_data(), 64, 0, CFG,
                  progress=False)


def test_padded_chunks_cover_every_index_in_order_and_pad_the_last():
    assert [(list(i), r) for i, r in train.padded_chunks(5, 2)] == [
        ([0, 1], 2), ([2, 3], 2), ([4, 4], 1)]


def test_sequence_batch_takes_rows_as_float32_with_layout_and_keep():
    rng = np.random.default_rng(0)
    data = {"visibility": rng.integers(0, 2, (4, 3, 2, 2), dtype=np.uint8),
            "occupancy": rng.integers(0, 2, (4, 3, 2, 2), dtype=np.uint8),
            "ego": rng.normal(size=(4, 3, 3)), "layout": np.ones((4, 2, 2, 1), np.uint8)}
    shown, keep = np.array([True, False, True]), np.zeros((3, 2, 2), bool)
    batch = train.sequence_batch(data, np.array([2, 0]), shown, keep)
    assert set(batch) == {"visibility", "occupancy", "ego", "layout", "shown", "keep"}
    for k in ("visibility", "occupancy", "ego", "layout"):
        assert batch[k].dtype == np.float32
        np.testing.assert_array_equal(batch[k], data[k][[2, 0]].astype(np.float32))
    assert batch["shown"] is shown and batch["keep"] is keep
    no_layout = train.sequence_batch({k: v for k, v in data.items() if k != "layout"},
                                     np.array([1]), shown)
    assert set(no_layout) == {"visibility", "occupancy", "ego", "shown"}
