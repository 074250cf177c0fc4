"""The native convolution kernels (dtrack.native, dtrack.conv's default on CPU): values and
gradients against XLA's convolution, which shapes they take, results independent of the thread
count, and the fallback where they cannot be built. Skipped where the kernels are unavailable
(no AVX-512 or no compiler)."""
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import conv, native
from dtrack import filter as dt
from dtrack.configs import with_features

with warnings.catch_warnings():
    warnings.simplefilter("ignore", RuntimeWarning)
    AVAILABLE = native.available()
needs_kernel = pytest.mark.skipif(not AVAILABLE, reason="native kernel unavailable here")


def rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


# (x shape, C_out, k, dilation): odd and even map counts, at most 8 output maps (the paired
# lanes), 9-16, leading batch dims, dilations, a row shorter than a pixel block.
CASES = [((2, 11, 13, 10), 7, 5, 1), ((3, 9, 31, 5), 16, 3, 2), ((2, 2, 8, 9, 16), 8, 5, 1),
         ((1, 12, 12, 3), 13, 7, 1), ((1, 20, 17, 16), 16, 3, 4), ((2, 5, 6, 1), 1, 3, 1),
         ((2, 11, 13, 32), 32, 3, 2), ((1, 9, 31, 18), 20, 3, 1), ((1, 10, 17, 32), 16, 3, 1)]


@needs_kernel
@pytest.mark.parametrize("shape,c_out,k,d", CASES)
def test_native_convolution_and_gradients_match_xla(shape, c_out, k, d):
    x = jax.random.normal(jax.random.key(0), shape)
    w = jax.random.normal(jax.random.key(1), (k, k, shape[-1], c_out))
    assert rel(native.conv_same(x, w, d), conv.conv2d_reference(x, w, d)) < 1e-5

    def loss(x, w, f):
        return jnp.sum(jnp.sin(f(x, w)))

    want = jax.grad(loss, argnums=(0, 1))(x, w, lambda x, w: conv.conv2d_reference(x, w, d))
    # the wider shapes go to the kernel with the fused cell only
    with conv.native_kernels(), conv.fused_cell(c_out > 16 or shape[-1] == 32):
        step = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
        f = lambda x, w: conv.conv2d((x,), w, d)  # noqa: E731
        got = step(x, w, f)
        hlo = step.lower(x, w, f).as_text()
    assert rel(got[0], want[0]) < 1e-5 and rel(got[1], want[1]) < 1e-5
    # forward and input gradient on the kernel, and its weight gradient
    assert hlo.count(native.TARGET) == 2 and hlo.count(native.GRADIENT_TARGET) == 1


@needs_kernel
@pytest.mark.parametrize("maps,c_out,k,d", [((3, 8), 8, 5, 1), ((8, 8), 16, 3, 2),
                                            ((2, 16), 16, 3, 1), ((1, 4, 3), 5, 3, 1)])
def test_a_cells_parts_are_convolved_without_writing_out_their_concatenation(maps, c_out, k, d):
    """conv2d((x, h), w) on the kernels reads the parts where they are: the values and
    gradients of the concatenation's convolution, and no concatenate in the compiled step
    (XLA's kernels need one in the forward and one in the weight gradient)."""
    keys = jax.random.split(jax.random.key(0), len(maps) + 1)
    parts = tuple(jax.random.normal(key, (2, 13, 11, m)) for key, m in zip(keys, maps))
    w = jax.random.normal(keys[-1], (k, k, sum(maps), c_out))

    def loss(w, *parts):
        return jnp.sum(jnp.sin(conv.conv2d(parts, w, d)))

    grad = jax.grad(loss, argnums=tuple(range(1 + len(parts))))
    want = jax.grad(lambda w, *p: jnp.sum(jnp.sin(conv.conv2d_reference(
        jnp.concatenate(p, -1), w, d))), argnums=tuple(range(1 + len(parts))))(w, *parts)
    with conv.native_kernels():
        got = jax.jit(grad)(w, *parts)
        hlo = jax.jit(grad).lower(w, *parts).compile().as_text()
    with conv.native_kernels(False):  # a new function: jit caches the trace of `grad`
        xla = jax.jit(lambda *a: grad(*a)).lower(w, *parts).compile().as_text()
    for a, b in zip(got, want):
        assert rel(a, b) < 1e-5
    n_concat = lambda text: len(re.findall(r"= f32\[[\d,]*\]\S* concatenate\(", text))  # noqa: E731
    # three parts: the kernels take two arrays, so the last two are joined once (and the
    # weight gradient reuses it)
    assert n_concat(hlo) == (0 if len(parts) == 2 else 1)
    assert "concatenate" in xla
    with pytest.raises(ValueError, match="must share"):
        native.conv_same((parts[0], parts[1][:, :5]), w, d)


@needs_kernel
@pytest.mark.parametrize("maps,c_out,k", [(16, 16, 5), (16, 8, 5), (10, 8, 3), (6, 5, 3),
                                           (16, 1, 7), (8, 1, 7)])
def test_a_pixels_sums_do_not_depend_on_the_block_it_falls_in(maps, c_out, k):
    # The kernels sweep a row in blocks of pixels and end it with one shorter block. Widening
    # the image by zeros on the right moves every pixel into other blocks, and leaves each
    # pixel of the narrow image the same neighbourhood: its output must be the same bits.
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(2, 6, 45, maps)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, k, maps, c_out)), jnp.float32)
    conv_fn = native.conv_one_map if c_out == 1 else native.conv_same
    narrow = np.asarray(conv_fn(x, w, 1))
    for extra in range(1, 16):
        wide = jnp.pad(x, ((0, 0), (0, 0), (0, extra), (0, 0)))
        np.testing.assert_array_equal(np.asarray(conv_fn(wide, w, 1))[:, :, :45], narrow,
                                      err_msg=f"{extra} columns more")


@needs_kernel
def test_native_weight_gradient_takes_up_to_32_output_maps_and_any_input_maps():
    x = jax.random.normal(jax.random.key(0), (2, 14, 15, 33))
    g = jax.random.normal(jax.random.key(1), (2, 14, 15, 27))
    assert rel(native.weight_gradient(x, g, 3, 2), conv.weight_gradient(x, g, 3, 2)) < 1e-5
    with pytest.raises(ValueError, match="at most 32 output maps"):
        native.weight_gradient(x, jnp.zeros((2, 14, 15, 33)), 3, 1)


def test_which_convolutions_the_kernel_takes_and_the_switch_off():
    """At most 16 maps out; in, at most 16, or up to 64 that are not a multiple of 8 (XLA's
    YNNPACK path is as fast for those). With `wide` (the fused cell) up to 32 out, and 32 in (a
    16-map cell's [x, h]). float32 only. Inside `native_kernels(False)` nothing traces to the
    kernels."""
    assert native.supports((1, 8, 8, 18), (3, 3, 18, 16), jnp.float32)
    assert not native.supports((1, 8, 8, 32), (3, 3, 32, 16), jnp.float32)
    assert not native.supports((1, 8, 8, 16), (3, 3, 16, 17), jnp.float32)
    assert native.supports((1, 8, 8, 32), (3, 3, 32, 16), jnp.float32, wide=True)
    assert native.supports((1, 8, 8, 32), (3, 3, 32, 32), jnp.float32, wide=True)
    assert native.supports((1, 8, 8, 16), (3, 3, 16, 17), jnp.float32, wide=True)
    assert not native.supports((1, 8, 8, 16), (3, 3, 16, 33), jnp.float32, wide=True)
    assert not native.supports((1, 8, 8, 24), (3, 3, 24, 16), jnp.float32, wide=True)
    assert not native.supports((1, 8, 8, 66), (3, 3, 66, 16), jnp.float32)
    assert native.supports((1, 8, 8, 16), (3, 3, 16, 16), jnp.float32)
    assert not native.supports((1, 8, 8, 16), (3, 3, 16, 16), jnp.float64)
    assert native.supports_one_map((1, 8, 8, 8), (7, 7, 8, 1), jnp.float32)
    assert not native.supports_one_map((1, 8, 8, 12), (7, 7, 12, 1), jnp.float32)
    x = jnp.ones((1, 8, 8, 24))
    w = jnp.ones((3, 3, 24, 16))
    with conv.native_kernels():
        hlo = jax.jit(lambda x, w: conv.conv2d(x, w)).lower(x, w).as_text()
    assert native.TARGET not in hlo
    with conv.native_kernels(False):
        hlo = jax.jit(jax.grad(lambda x, w, v: (conv.conv2d((x,), w).sum()
                                                + conv.conv2d_one_map(x, v).sum()),
                               argnums=(0, 1, 2))).lower(
            jnp.ones((1, 8, 8, 4)), jnp.ones((3, 3, 4, 4)), jnp.ones((7, 7, 4, 1))).as_text()
    assert "dtrack_conv" not in hlo
    with pytest.raises(ValueError, match="at most 32 maps out"):
        native.conv_same(x, w, 1)


@needs_kernel
@pytest.mark.parametrize("shape,k,d", [((2, 11, 13, 16), 7, 1), ((3, 9, 31, 8), 5, 2),
                                       ((1, 5, 7, 4), 3, 1), ((2, 2, 6, 5, 1), 7, 1),
                                       ((1, 4, 3, 2), 3, 3)])
def test_native_one_map_convolution_and_gradients_match_xla(shape, k, d):
    """The decoder's convolution to one map: C in {1, 2, 4, 8, 16}, rows shorter and longer
    than a sweep, leading dims, dilation larger than the grid."""
    x = jax.random.normal(jax.random.key(0), shape)
    w = jax.random.normal(jax.random.key(1), (k, k, shape[-1], 1))
    want_y = conv.conv2d_reference(x, w, d)[..., 0]
    assert rel(native.conv_one_map(x, w, d), want_y) < 1e-5

    def loss(x, w, f):
        return jnp.sum(jnp.sin(f(x, w)))

    want = jax.grad(loss, argnums=(0, 1))(x, w, lambda x, w: conv.conv2d_reference(x, w, d)[..., 0])
    with conv.native_kernels():
        step = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
        f = lambda x, w: conv.conv2d_one_map(x, w, d)  # noqa: E731
        got = step(x, w, f)
        hlo = step.lower(x, w, f).as_text()
    assert rel(got[0], want[0]) < 1e-5 and rel(got[1], want[1]) < 1e-5
    targets = re.findall(r"dtrack_conv_\w+", hlo)  # forward, input and weight gradient
    assert sorted(targets) == sorted([native.ONE_MAP_TARGET, native.TARGET,
                                      native.ONE_MAP_GRADIENT_TARGET]), targets


@needs_kernel
def test_results_do_not_depend_on_the_thread_count(tmp_path):
    """The kernels split their work over XLA's thread pool: bit for bit the same outputs with
    one thread (a child pinned to one core) as with this process's threads."""
    import os
    import subprocess
    import sys

    code = ("import sys, numpy as np, jax\n"
            "from dtrack import native\n"
            "assert native.available()\n"
            "x = jax.random.normal(jax.random.key(0), (3, 40, 37, 16))\n"
            "w = jax.random.normal(jax.random.key(1), (5, 5, 16, 8))\n"
            "v = jax.random.normal(jax.random.key(2), (7, 7, 16, 1))\n"
            "g = jax.random.normal(jax.random.key(3), (3, 40, 37, 8))\n"
            "out = [native.conv_same(x, w, 1), native.weight_gradient(x, g, 5, 2),\n"
            "       native.conv_one_map(x, v, 1), native.one_map_weight_gradient(x, g[..., 0], 7, 1)]\n"
            "np.savez(sys.argv[1], *[np.asarray(o) for o in out])\n")
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        pytest.skip("needs two cores to compare one thread with several")
    runs = {"one": [cores[0]], "all": cores}
    for name, mask in runs.items():
        pin = f"import os; os.sched_setaffinity(0, {mask})\n"
        out = subprocess.run([sys.executable, "-c", pin + code, str(tmp_path / name)],
                             capture_output=True, text=True, timeout=300,
                             env={**os.environ, "JAX_PLATFORMS": "cpu"})
        assert out.returncode == 0, out.stderr[-2000:]
    one, every = np.load(tmp_path / "one.npz"), np.load(tmp_path / "all.npz")
    for key in one.files:
        np.testing.assert_array_equal(one[key], every[key])


@needs_kernel
def test_training_step_with_native_kernels_matches_the_default():
    """GRU3_VO (4 maps, 3x3, with the warp) on 12 x 12: the same loss and gradients as the
    default kernels to float rounding, and the scanned filter keeps its structure."""
    cfg = with_features(dt.build("GRU3_VO", grid_shape=(12, 12)), 4, 3)
    params = dt.init_params(jax.random.key(0), cfg)
    rng = np.random.default_rng(0)
    shape = (2, 6, 12, 12)
    vis = (rng.random(shape) > 0.3).astype(np.float32)
    batch = {"visibility": vis, "occupancy": vis * (rng.random(shape) > 0.8),
             "ego": (rng.normal(size=(2, 6, 3)) * 0.3).astype(np.float32),
             "shown": np.array([1, 1, 1, 0, 0, 0], bool)}
    loss = lambda p: dt.sequence_loss(cfg, p, batch)[0]  # noqa: E731
    want_v, want_g = jax.value_and_grad(loss)(params)
    with conv.native_kernels():
        got_v, got_g = jax.jit(jax.value_and_grad(loss))(params)
    assert abs(float(got_v) - float(want_v)) < 1e-5 * abs(float(want_v))
    for a, b in zip(jax.tree.leaves(got_g), jax.tree.leaves(want_g)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * float(jnp.max(jnp.abs(b))))


def test_without_a_compiler_the_kernel_is_off_with_a_warning(monkeypatch):
    monkeypatch.setattr(native, "_STATE", {})
    monkeypatch.setattr(native, "_compiler", lambda: None)
    monkeypatch.setattr(native, "_cpu_flags", lambda: {"avx512f"})
    monkeypatch.setattr(native.platform, "system", lambda: "Linux")
    monkeypatch.setattr(native.platform, "machine", lambda: "x86_64")
    with warnings.catch_warnings():  # the default use: falls back without a word
        warnings.simplefilter("error")
        assert native.available(quiet=True) is False
    with pytest.warns(RuntimeWarning, match="no C.. compiler"):  # asked for: says why, once
        assert native.available() is False
    x = jax.random.normal(jax.random.key(0), (1, 9, 9, 4))
    w = jax.random.normal(jax.random.key(1), (3, 3, 4, 5))
    with conv.native_kernels():
        hlo = jax.jit(lambda x, w: conv.conv2d(x, w)).lower(x, w).as_text()
        y = conv.conv2d(x, w)
    assert native.TARGET not in hlo
    np.testing.assert_allclose(y, conv.conv2d_reference(x, w), rtol=1e-6, atol=1e-6)


def test_a_failed_build_is_reported_and_falls_back(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_STATE", {})
    monkeypatch.setattr(native, "_cpu_flags", lambda: {"avx512f"})
    monkeypatch.setattr(native.platform, "system", lambda: "Linux")
    monkeypatch.setattr(native.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(native, "_compiler", lambda: "/bin/false")
    monkeypatch.setenv("DTRACK_CACHE_DIR", str(tmp_path))
    with pytest.warns(RuntimeWarning, match="building it failed"):
        assert native.available() is False
    assert not list(tmp_path.glob("*.so"))


_TWO_DEVICE_CHILD = r'''
import json, re, numpy as np, jax
from dtrack import filter as dt, native, train
from dtrack.configs import with_features
assert native.available() and len(jax.devices()) == 2
cfg = with_features(dt.build("GRU3_VO", grid_shape=(12, 12)), 4, 3)
params = dt.init_params(jax.random.key(0), cfg)
rng = np.random.default_rng(0)
shape = (4, 6, 12, 12)
vis = (rng.random(shape) > 0.3).astype(np.float32)
batch = {"visibility": vis, "occupancy": vis * (rng.random(shape) > 0.8),
         "ego": (rng.normal(size=(4, 6, 3)) * 0.3).astype(np.float32),
         "shown": np.array([1, 1, 1, 0, 0, 0], bool)}
step = jax.jit(jax.value_and_grad(lambda p, b: dt.sequence_loss(cfg, p, b)[0]))
one = jax.device_get(step(params, batch))
mesh = train.DataParallel()
split = mesh.place(batch, 4, 4)
hlo = step.lower(params, split).compile().as_text()
two = jax.device_get(step(params, split))
calls = re.findall(r'= f32\[([\d,]*)\][^\n]*custom_call_target="(dtrack_\w+)"', hlo)
from dtrack import conv  # vmapped (an ensemble's members): the plain, looped call
xs, ws = jax.random.normal(jax.random.key(0), (3, 2, 8, 8, 4)), jax.random.normal(jax.random.key(1), (3, 3, 3, 4, 4))
vm = jax.jit(jax.vmap(lambda x, w: conv.conv2d(x, w)))(xs, ws)
vmap_err = float(np.max(np.abs(vm - jax.vmap(conv.conv2d_reference)(xs, ws))))
print(json.dumps({"loss": [float(one[0]), float(two[0])], "vmap_err": vmap_err,
                  "grad": max(float(np.max(np.abs(a - b)) / (np.max(np.abs(a)) + 1e-30))
                              for a, b in zip(jax.tree.leaves(one[1]), jax.tree.leaves(two[1]))),
                  "calls": sorted(set(calls)), "all_gather": "all-gather" in hlo}))
'''


@needs_kernel
def test_two_devices_run_the_kernels_on_their_own_share_of_the_batch():
    """Under `train.DataParallel` on two CPU devices (a child: the count is fixed when jax
    starts) each device runs the kernels on its half of the batch, with no gather, and the
    weight gradients are summed across devices: the same loss and gradients as one device.
    Under vmap (no batching rule for the partitioned call) the plain call serves."""
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", _TWO_DEVICE_CHILD], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert abs(got["loss"][0] - got["loss"][1]) < 1e-5 * abs(got["loss"][0])
    assert got["grad"] < 1e-4 and not got["all_gather"] and got["vmap_err"] < 1e-4
    targets = {t for _, t in got["calls"]}
    assert targets == {native.TARGET, native.GRADIENT_TARGET, native.ONE_MAP_TARGET,
                       native.ONE_MAP_GRADIENT_TARGET}
    for dims, target in got["calls"]:  # a grid-shaped call holds 2 of the 4 sequences
        if target in (native.TARGET, native.ONE_MAP_TARGET):
            assert dims.split(",")[:3] == ["2", "12", "12"], (dims, target)


def test_the_environment_switch_takes_0_or_1_and_names_itself_otherwise():
    assert conv.native_from_env(None) is True and conv.native_from_env("") is True
    assert conv.native_from_env("0") is False and conv.native_from_env("1") is True
    assert conv.fused_from_env(None) is True and conv.fused_from_env("") is True
    assert conv.fused_from_env("0") is False and conv.fused_from_env("1") is True
    with pytest.raises(ValueError, match="DTRACK_FUSED_CELL must be 0 or 1"):
        conv.fused_from_env("on")
    with pytest.raises(ValueError, match="DTRACK_NATIVE_CONV must be 0 or 1.*'yes'"):
        conv.native_from_env("yes")
