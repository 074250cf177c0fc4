"""The benchmarks' cost model and configuration (no timing: timings are the benchmark's job)."""
import pytest

from dtrack import filter as dt
from dtrack.cell import conv_flops, network_convolutions, training_flops
from dtrack.configs import with_features
from experiments import benchmark_tracking as bt
from experiments import moving_sensor


def test_benchmark_sizes_are_the_moving_sensor_presets_networks():
    for size, (features, kernel) in bt.SIZES.items():
        preset = moving_sensor.PRESETS[size][1]
        assert (preset.features, preset.kernel) == (features, kernel), size
        tcfg = bt.tracker_config(size)
        assert tcfg == moving_sensor.tracker_config(preset, "GRU3_VO", 2)


def test_network_convolutions_and_flops_of_a_small_gru():
    """GRU3_VO with 4 maps, 3x3, on 10 x 12: per layer a gates (2C) and a candidate (C)
    convolution of [x, h], then the 7x7 decoder of the stacked state; FLOPs = 2 x MACs and a
    training step is three forward passes' worth per frame."""
    cfg = with_features(dt.build("GRU3_VO", grid_shape=(10, 12)), 4, 3)
    convs = network_convolutions(cfg, batch=2)
    shapes = [(x, w) for x, w, _ in convs.values()]
    c_in = [2, 4, 4]
    expect = []
    for c in c_in:
        expect += [((2, 10, 12, c + 4), (3, 3, c + 4, 8)), ((2, 10, 12, c + 4), (3, 3, c + 4, 4))]
    k = cfg.decoder_kernel
    expect.append(((2, 10, 12, cfg.decoder_features), (k, k, cfg.decoder_features, 1)))
    assert shapes == expect
    assert conv_flops((2, 10, 12, 6), (3, 3, 6, 8)) == 2 * 2 * 10 * 12 * 9 * 6 * 8
    per_step = sum(conv_flops(x, w) for x, w in expect)
    assert training_flops(cfg, 2, 5) == pytest.approx(3 * 5 * per_step)


def test_benchmark_rejects_unknown_sizes():
    with pytest.raises(ValueError, match="--sizes must name sizes"):
        bt.Config(sizes=("huge",))


def test_op_kinds_finds_each_convolution_of_a_training_step_once():
    """GRU3_VO with 4 maps on 10 x 12: the compiled training step holds one forward, one
    input-gradient and one weight-gradient convolution per cell convolution (six: gates and
    candidate of three layers; the decoder is a matrix product and counts as other work), on
    XLA's kernels (the breakdown's worker; a native kernel is a custom call, other work)."""
    import collections

    import jax
    import numpy as np

    from dtrack import conv

    cfg = with_features(dt.build("GRU3_VO", grid_shape=(10, 12)), 4, 3)
    params = dt.init_params(jax.random.key(0), cfg)
    batch = jax.tree.map(np.asarray, bt.synthetic_batch(cfg, 2, 4))
    step = jax.jit(jax.grad(lambda p, b: dt.sequence_loss(cfg, p, b)[0]))
    with conv.native_kernels(False):
        hlo = step.lower(params, batch).compile().as_text()
    kinds = bt.op_kinds(hlo, cfg.grid_shape)
    counts = collections.Counter(kinds.values())
    assert counts["forward_conv"] == counts["input_grad_conv"] == counts["weight_grad_conv"] == 6
    assert counts["other"] > 0 and set(counts) == set(bt.BREAKDOWN)


def test_op_kinds_counts_native_kernels_by_their_target():
    """The same step on dtrack.native's kernels: the six cell convolutions and the decoder's
    one-map kernel, each once forward, once for its input gradient and once for its weights."""
    import collections
    import warnings

    import jax
    import numpy as np

    from dtrack import conv, native

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if not native.available():
            pytest.skip("native kernels unavailable here")
    cfg = with_features(dt.build("GRU3_VO", grid_shape=(10, 12)), 4, 3)
    params = dt.init_params(jax.random.key(0), cfg)
    batch = jax.tree.map(np.asarray, bt.synthetic_batch(cfg, 2, 4))
    step = jax.jit(jax.grad(lambda p, b: dt.sequence_loss(cfg, p, b)[0]))
    with conv.native_kernels():
        hlo = step.lower(params, batch).compile().as_text()
    counts = collections.Counter(bt.op_kinds(hlo, cfg.grid_shape).values())
    assert counts["forward_conv"] == counts["input_grad_conv"] == counts["weight_grad_conv"] == 7


def test_paired_ratio_cancels_a_drifting_core_speed():
    """The core runs at two speeds (step times 1x and 1.5x) and switches between repeats;
    torch takes 1.3x dtrack's time at either. Once, it switches between dtrack's step and
    torch's right after it. Each series then has about half its steps at each speed, so the
    ratio of the medians takes dtrack's slow level and torch's fast one (0.87), while the
    median of the per-repeat ratios stays at 1.3."""
    import numpy as np

    level_dtrack = np.array([1.0, 1.0, 1.0, 1.5, 1.5, 1.5, 1.5])
    level_torch = np.array([1.0, 1.0, 1.0, 1.0, 1.5, 1.5, 1.5])  # the switch in repeat 3
    dtrack, torch = list(1.0 * level_dtrack), list(1.3 * level_torch)
    assert np.median(torch) / np.median(dtrack) == pytest.approx(1.3 / 1.5)
    assert bt.paired_ratio(torch, dtrack) == pytest.approx(1.3)
    with pytest.raises(ValueError, match="equally long"):
        bt.paired_ratio([1.0, 2.0], [1.0])


def test_median_times_alternates_the_order_so_pairs_stay_adjacent():
    """Odd repeats run the commands in reverse, so every two neighbours of `commands` are
    timed one right after the other in each repeat; the medians and the raw series come back
    per command."""
    calls = []

    class Fake:
        def __init__(self, name):
            self.name = name

        def __call__(self, cmd):
            calls.append((self.name, cmd))
            return {"wall": float(len(calls)), "cpu": 1.0, "faults": 0}

    workers = {"a": Fake("a"), "b": Fake("b")}
    commands = {"x": ("a", "train"), "y": ("b", "train"), "z": ("a", "forward")}
    times = bt._median_times(workers, commands, 3)
    assert calls == [("a", "train"), ("b", "train"), ("a", "forward"),
                     ("a", "forward"), ("b", "train"), ("a", "train"),
                     ("a", "train"), ("b", "train"), ("a", "forward")]
    assert times["x"]["steps"] == [1.0, 6.0, 7.0] and times["x"]["wall"] == 6.0
    assert times["y"]["steps"] == [2.0, 5.0, 8.0]
    assert times["z"]["steps"] == [3.0, 4.0, 9.0]
