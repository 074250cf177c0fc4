"""Native CPU kernels for the narrow convolutions of the tracker cells (the default on CPU).

XLA:CPU runs a convolution with at most 16 input and output maps on Eigen's generic kernel
(wider ones go to YNNPACK), at a third to a half of what a direct kernel reaches for the 5x5,
8-16-map convolutions of GRU3_VO at 45 x 45, and the decoder's convolution to one map at a
tenth (`python -m experiments.benchmark_tracking`, column `native_gain` of table
`vs_pytorch`). `dtrack/_native/conv.cc` holds such kernels: 'same' NHWC convolutions and their
weight gradients on AVX-512, called from XLA as typed FFI custom calls on XLA's intra-op
thread pool (each chunk writes its own outputs, so results do not depend on the thread count).

They are compiled on first use with the system's C++ compiler (`$CXX`, else `c++` or `g++`),
`-O3 -march=native`, into `$DTRACK_CACHE_DIR` (default `~/.cache/dtrack`), once per source,
jaxlib version and CPU. Nothing is compiled at import. Where there is no compiler, no AVX-512
or no Linux x86-64, `available()` is False and `dtrack.conv` keeps XLA's convolutions (warning
only where the kernels were asked for with `DTRACK_NATIVE_CONV=1`); a failed build always
warns. `DTRACK_NATIVE_CONV=0` keeps XLA's kernels for a process, `dtrack.conv.native_kernels()`
switches for what is traced inside it. The kernels sum in another order than XLA's, so results
agree with XLA's to float rounding only. The file also holds the elementwise stages of the fused
GRU cell (`gru_*`; `dtrack.conv.fused_cell`).
"""
from __future__ import annotations

import ctypes
import hashlib
import math
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
import warnings
from functools import partial

import jax
import jax.custom_batching
import jax.numpy as jnp
import numpy as np
from jax.experimental.custom_partitioning import custom_partitioning
from jax.sharding import NamedSharding, PartitionSpec

MAX_FEATURES = 16
"""`conv_same` takes convolutions with at most this many output maps, and as many input maps or
up to MAX_INPUT_FEATURES that are not a multiple of 8 (XLA runs those on YNNPACK's fast path
otherwise, as fast as this kernel: `supports`)."""
MAX_WIDE_FEATURES = 32
"""With `wide` (the fused cell), up to this many output maps, and 32 input maps as well."""
MAX_INPUT_FEATURES = 64
MAX_GRADIENT_FEATURES = 32
"""`weight_gradient` takes kernels with at most this many output maps (any number in)."""
TARGET = "dtrack_conv_same"
GRADIENT_TARGET = "dtrack_conv_weight_gradient"
ONE_MAP_TARGET = "dtrack_conv_one_map"
ONE_MAP_GRADIENT_TARGET = "dtrack_conv_one_map_weight_gradient"
_GRU_STAGES = (("forward_gates", "ForwardGates"), ("forward_cand", "ForwardCand"),
               ("backward_a", "BackwardA"), ("backward_b", "BackwardB"), ("backward_c", "BackwardC"))
_SOURCE = pathlib.Path(__file__).with_name("_native") / "conv.cc"
_STATE: dict = {}


def _cpu_flags() -> set[str]:
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def cache_dir() -> pathlib.Path:
    """Where the compiled kernel is kept: `$DTRACK_CACHE_DIR`, else `~/.cache/dtrack`."""
    root = os.environ.get("DTRACK_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "dtrack")
    return pathlib.Path(root)


def _build(cxx: str, flags: set[str]) -> pathlib.Path:
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(source + jax.__version__.encode() + platform.machine().encode()
                         + " ".join(sorted(flags)).encode() + cxx.encode()).hexdigest()[:16]
    out = cache_dir() / f"conv_{key}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        lib = pathlib.Path(tmp) / out.name
        cmd = [cxx, "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-w",
               "-I", jax.ffi.include_dir(), str(_SOURCE), "-o", str(lib)]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{run.stderr[-2000:]}")
        os.replace(lib, out)  # atomic: a concurrent process sees the old or the whole file
    return out


def available(quiet: bool = False) -> bool:
    """Whether the kernels can run here (built and registered on the first call). Where they
    cannot, the reason is warned once; with `quiet`, only a failed build is (no Linux x86-64,
    AVX-512 or compiler is the expected case of other machines, where XLA's kernels serve)."""
    if "ok" not in _STATE:
        _STATE.update(ok=False, reason=None, failed=False, warned=False)
        flags, cxx = _cpu_flags(), _compiler()
        if platform.system() != "Linux" or platform.machine() != "x86_64":
            _STATE["reason"] = (f"needs Linux on x86_64, not {platform.system()} on "
                                f"{platform.machine()}")
        elif "avx512f" not in flags:
            _STATE["reason"] = "the CPU has no AVX-512"
        elif cxx is None:
            _STATE["reason"] = "no C++ compiler ($CXX, c++, g++ or clang++) on PATH"
        else:
            try:
                lib = ctypes.cdll.LoadLibrary(str(_build(cxx, flags)))
                jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.DtrackConvSame),
                                            platform="cpu")
                for target, symbol in ((GRADIENT_TARGET, lib.DtrackConvWeightGradient),
                                       (ONE_MAP_TARGET, lib.DtrackConvOneMap),
                                       (ONE_MAP_GRADIENT_TARGET, lib.DtrackConvOneMapGradient),
                                       *((f"dtrack_gru_{s}", getattr(lib, f"DtrackGru{n}"))
                                         for s, n in _GRU_STAGES)):
                    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(symbol),
                                                platform="cpu")
                _STATE["ok"] = True
            except Exception as e:  # a failed build must not stop training on XLA's kernel
                _STATE["reason"], _STATE["failed"] = f"building it failed: {e}", True
    reason = _STATE["reason"]
    if reason and not _STATE["warned"] and (not quiet or _STATE["failed"]):
        _STATE["warned"] = True
        warnings.warn(f"dtrack.native: the native convolution is off ({reason}); "
                      "dtrack.conv uses XLA's", RuntimeWarning, stacklevel=2)
    return _STATE["ok"]


def supports(x_shape, w_shape, dtype, wide: bool = False) -> bool:
    """Whether `conv_same` takes this convolution: float32, at most MAX_FEATURES maps out, and
    at most MAX_FEATURES in or up to MAX_INPUT_FEATURES in that are not a multiple of 8 (where
    XLA:CPU runs a convolution on YNNPACK at this kernel's rate or better, one-core probes:
    24 or 32 maps to 16 at 75-98 GFLOP/s on either; 17, 18 or 31 maps in, XLA 29-58, this
    kernel 69-82). With `wide`, also up to MAX_WIDE_FEATURES out and 32 in (the fused cell's
    16-map layers, whose elementwise stages read the kernel's output). Static: read at trace
    time."""
    ci, co = w_shape[2], w_shape[3]
    if wide and co <= MAX_WIDE_FEATURES and ci == MAX_WIDE_FEATURES:
        return jnp.dtype(dtype) == jnp.float32
    most = MAX_WIDE_FEATURES if wide else MAX_FEATURES
    return (jnp.dtype(dtype) == jnp.float32 and co <= most
            and (ci <= MAX_FEATURES or (ci <= MAX_INPUT_FEATURES and ci % 8 != 0)))


def _two_parts(x) -> tuple[jax.Array, jax.Array]:
    """An array, or a tuple of arrays read as their concatenation along the last axis, as the
    kernels' two inputs `(a, b)`: `b` has no maps where there is one array; a third and later
    array are concatenated into `b`."""
    parts = tuple(x) if isinstance(x, (tuple, list)) else (x,)
    if len(parts) == 1:
        return parts[0], jnp.zeros(parts[0].shape[:-1] + (0,), parts[0].dtype)
    rest = parts[1] if len(parts) == 2 else jnp.concatenate(parts[1:], -1)
    return parts[0], rest


def _joined(x) -> tuple[tuple[int, ...], jnp.dtype]:
    """Shape and dtype of the concatenation that `x` (an array or a tuple of arrays) stands for."""
    parts = tuple(x) if isinstance(x, (tuple, list)) else (x,)
    if any(q.shape[:-1] != parts[0].shape[:-1] or q.dtype != parts[0].dtype for q in parts):
        raise ValueError(f"dtrack.native: the parts of x must share (..., H, W) and dtype, got "
                         f"{[(q.shape, str(q.dtype)) for q in parts]}")
    return parts[0].shape[:-1] + (sum(q.shape[-1] for q in parts),), parts[0].dtype


def conv_same(x, w: jax.Array, dilation: int) -> jax.Array:
    """Stride-1 'same' convolution, `(..., H, W, C_in)` with `(k, k, C_in, C_out)` ->
    `(..., H, W, C_out)`, zero padding; the same sums as `lax.conv_general_dilated`. `x` may be
    a tuple of arrays, convolved as their concatenation along the maps without writing it out
    (a cell's `(x, h)`). Needs `available()` and `supports(...)`; no derivative of its own
    (dtrack.conv's custom VJP provides it)."""
    shape, dtype = _joined(x)
    if not supports(shape, w.shape, dtype, wide=True) or shape[-1] != w.shape[2]:
        raise ValueError(f"dtrack.native.conv_same: needs float32, at most {MAX_WIDE_FEATURES} "
                         f"maps out and a number of maps in that `supports(..., wide=True)` "
                         f"takes, got x {shape} {dtype}, w {w.shape}")
    return _per_shard(_conv_same_split, _conv_same, (*_two_parts(x), w.astype(jnp.float32)),
                      dilation)


def _conv_same(dilation, a, b, w):
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(a.shape[:-1] + (w.shape[3],),
                                                         jnp.float32),
                            vmap_method="sequential")
    return call(a, b, w, dilation=np.int64(dilation))


def supports_gradient(x_shape, g_shape, dtype) -> bool:
    """Whether `weight_gradient` takes this one: float32, at most MAX_GRADIENT_FEATURES output
    maps. Static: read at trace time."""
    return jnp.dtype(dtype) == jnp.float32 and g_shape[-1] <= MAX_GRADIENT_FEATURES


def weight_gradient(x, g: jax.Array, k: int, dilation: int) -> jax.Array:
    """`dw[a, b, i, o] = sum_{n,y,x} xpad[n, y + a d, x + b d, i] g[n, y, x, o]`, the kernel
    gradient of `conv_same` (and of `dtrack.conv.conv2d`): x `(..., H, W, C_in)` (or a tuple
    of arrays, as in `conv_same`), g `(..., H, W, C_out)` -> `(k, k, C_in, C_out)`."""
    shape, dtype = _joined(x)
    if not supports_gradient(shape, g.shape, dtype) or shape[:-1] != g.shape[:-1]:
        raise ValueError(f"dtrack.native.weight_gradient: needs float32, the same leading dims "
                         f"and at most {MAX_GRADIENT_FEATURES} output maps, got x {shape} "
                         f"{dtype}, g {g.shape}")
    return _per_shard(_weight_gradient_split, _weight_gradient,
                      (*_two_parts(x), g.astype(jnp.float32)), k, dilation, summed=True)


def _weight_gradient(k, dilation, a, b, g):
    call = jax.ffi.ffi_call(GRADIENT_TARGET, jax.ShapeDtypeStruct(
        (k, k, a.shape[-1] + b.shape[-1], g.shape[-1]), jnp.float32), vmap_method="sequential")
    return call(a, b, g, k=np.int64(k), dilation=np.int64(dilation))


def supports_one_map(x_shape, w_shape, dtype) -> bool:
    """Whether `conv_one_map` (and `one_map_weight_gradient`) take this one: float32, one
    output map, a number of input maps that divides 16, kernel side at most 11."""
    return (jnp.dtype(dtype) == jnp.float32 and w_shape[3] == 1 and 16 % w_shape[2] == 0
            and w_shape[0] <= 11)


def conv_one_map(x: jax.Array, w: jax.Array, dilation: int) -> jax.Array:
    """'Same' convolution to one map (the occupancy decoder), `(..., H, W, C)` with
    `(k, k, C, 1)` -> `(..., H, W)`: the row of C-map pixels swept as flat 16-lane vectors,
    each run of C lanes summed into its pixel. Needs `available()` and `supports_one_map`."""
    if not supports_one_map(x.shape, w.shape, x.dtype) or x.shape[-1] != w.shape[2]:
        raise ValueError(f"dtrack.native.conv_one_map: needs float32, w (k, k, C, 1) with C "
                         f"dividing 16 and k <= 11, x (..., H, W, C), got x {x.shape} "
                         f"{x.dtype}, w {w.shape}")
    return _per_shard(_one_map_split, _one_map, (x, w[..., 0].astype(jnp.float32)), dilation)


def _one_map(dilation, x, w):
    call = jax.ffi.ffi_call(ONE_MAP_TARGET, jax.ShapeDtypeStruct(x.shape[:-1], jnp.float32),
                            vmap_method="sequential")
    return call(x, w, dilation=np.int64(dilation))


def one_map_weight_gradient(x: jax.Array, g: jax.Array, k: int, dilation: int) -> jax.Array:
    """The kernel gradient of `conv_one_map`: x `(..., H, W, C)`, g `(..., H, W)` ->
    `(k, k, C, 1)`, `dw[a, b, c] = sum_{n,y,x} xpad[n, y + a d, x + b d, c] g[n, y, x]`."""
    if (not supports_one_map(x.shape, (k, k, x.shape[-1], 1), x.dtype)
            or x.shape[:-1] != g.shape):
        raise ValueError(f"dtrack.native.one_map_weight_gradient: needs float32, C dividing "
                         f"16, k <= 11 and g of x's shape without its maps, got x {x.shape} "
                         f"{x.dtype}, g {g.shape}, k {k}")
    return _per_shard(_one_map_gradient_split, _one_map_gradient, (x, g.astype(jnp.float32)),
                      k, dilation, summed=True)[..., None]


def _one_map_gradient(k, dilation, x, g):
    call = jax.ffi.ffi_call(ONE_MAP_GRADIENT_TARGET, jax.ShapeDtypeStruct(
        (k, k, x.shape[-1]), jnp.float32), vmap_method="sequential")
    return call(x, g, k=np.int64(k), dilation=np.int64(dilation))


# ----------------------------------------------------------------------------- fused GRU cell
# The elementwise stages of dtrack.cell's fused update (dtrack.conv.fused_cell): g = [f, r] has
# 2C maps, the others C; dxr and dxh, the input gradients of the candidate's and the gates'
# convolutions, have C_x + C maps (C_x = 0 where the input is not differentiated).
def _stage(target: str, out_shapes: tuple, *arrays: jax.Array, bias: jax.Array | None = None):
    """The custom call `dtrack_<target>` of `arrays` (and `bias`, second), after checking that
    they are float32 and share their leading dims (..., H, W)."""
    if any(a.dtype != jnp.float32 or a.shape[:-1] != arrays[0].shape[:-1] for a in arrays) or (
            bias is not None and bias.dtype != jnp.float32):
        raise ValueError(f"dtrack.native.{target}: needs float32 arrays sharing (..., H, W), got "
                         f"{[(a.shape, str(a.dtype)) for a in arrays]}"
                         + ("" if bias is None else f" and bias {bias.shape} {bias.dtype}"))
    args = arrays if bias is None else (arrays[0], bias, *arrays[1:])
    outs = tuple(jax.ShapeDtypeStruct(o, jnp.float32) for o in out_shapes)
    return jax.ffi.ffi_call(f"dtrack_{target}", outs if len(outs) > 1 else outs[0],
                            vmap_method="sequential")(*args)


def gru_forward_gates(pre, bias, h):
    """`(g, r h)` with g = sigmoid(pre + bias) = [f, r]; `bias` repeats with its own size:
    `(2C,)`, `(H, W, 2C)` or pre's shape."""
    return _stage("gru_forward_gates", (pre.shape, h.shape), pre, h, bias=bias)


def gru_forward_cand(pre, bias, g, h):
    """`(h', cand)` with cand = tanh(pre + bias) and h' = f h + (1 - f) cand."""
    return _stage("gru_forward_cand", (h.shape, h.shape), pre, g, h, bias=bias)


def gru_backward_a(dn, g, cand):
    """`dn (1 - f) (1 - cand^2)`: the candidate's pre-activation cotangent (dn that of h')."""
    return _stage("gru_backward_a", (dn.shape,), dn, g, cand)


def gru_backward_b(dn, g, h, cand, dxr):
    """`[dn (h - cand), drh h] g (1 - g)` with drh = dxr[..., C_x:]: the gates' cotangent."""
    return _stage("gru_backward_b", (g.shape,), dn, g, h, cand, dxr)


def gru_backward_c(dn, g, dxr, dxh):
    """`(dh, dx)`: dh = dn f + drh r + dxh[..., C_x:], dx = dxr[..., :C_x] + dxh[..., :C_x]."""
    c = dn.shape[-1]
    return _stage("gru_backward_c", (dn.shape, dxr.shape[:-1] + (dxr.shape[-1] - c,)),
                  dn, g, dxr, dxh)


# ----------------------------------------------------------------------------- several devices
# XLA cannot split a custom call over a mesh: it would gather the whole batch onto every device.
# With more than one device the calls go through `custom_partitioning`, which runs each on its
# device's share of the (leading) batch axis, the weights replicated, and sums the weight
# gradients over the shards (an all-reduce). With one device the plain call is traced.
def _lead_axes(shape):
    spec = getattr(shape.sharding, "spec", None)
    return spec[0] if spec is not None and len(spec) else None


def _batch_split(local, batched: tuple[bool, ...], summed: bool, rule, n_static: int):
    """`local(*static, *arrays)` partitioned along the leading axis of its first array: the
    arrays flagged in `batched` split like it, the others replicated; the result split like it
    too, or (`summed`) the shards' results summed and replicated."""
    @partial(custom_partitioning, static_argnums=tuple(range(n_static)))
    def split(*args):
        return local(*args)

    def out(mesh, axes):
        return NamedSharding(mesh, PartitionSpec() if summed else PartitionSpec(axes))

    def infer(*args):
        mesh, arg_shapes, _ = args[n_static:]
        return out(mesh, _lead_axes(arg_shapes[0]))

    def partition(*args):
        static, (mesh, arg_shapes, _) = args[:n_static], args[n_static:]
        axes = _lead_axes(arg_shapes[0])

        def lower(*arrays):
            y = local(*static, *arrays)
            return jax.lax.psum(y, axes) if summed and axes is not None else y

        arg_shardings = tuple(NamedSharding(mesh, PartitionSpec(axes) if b else PartitionSpec())
                              for b in batched)
        return mesh, lower, out(mesh, axes), arg_shardings

    split.def_partition(partition=partition, infer_sharding_from_operands=infer,
                        sharding_rule=rule)
    split.batched = batched  # read by _per_shard, which folds the batched arrays' leading dims
    return split


def _summed_rule(text):
    return lambda *args: (text, {"reduction_factors": ("n", "h", "w")})


_conv_same_split = _batch_split(_conv_same, (True, True, False), False,
                                "n h w c, n h w d, a b e o -> n h w o", 1)
_one_map_split = _batch_split(_one_map, (True, False), False, "n h w c, a b c -> n h w", 1)
_weight_gradient_split = _batch_split(_weight_gradient, (True, True, True), True,
                                      _summed_rule("n h w c, n h w d, n h w o -> a b e o"), 2)
_one_map_gradient_split = _batch_split(_one_map_gradient, (True, True), True,
                                       _summed_rule("n h w c, n h w -> a b c"), 2)


def _per_shard(split, local, arrays, *static, summed: bool = False):
    """`local(*static, *arrays)`, through `split` (its partitioned form) when JAX sees more
    than one device. The leading dims of the arrays that `split` batches (all but a forward's
    kernel) are folded into one."""
    if jax.device_count() == 1:
        return local(*static, *arrays)
    lead = arrays[0].shape[:-3]
    n = math.prod(lead)
    arrays = tuple(a.reshape((n,) + a.shape[len(lead):]) if b else a
                   for a, b in zip(arrays, split.batched))

    # custom_partitioning has no batching rule: under vmap, the plain call (looped by its
    # vmap_method) instead.
    @jax.custom_batching.custom_vmap
    def call(*arrays):
        return split(*static, *arrays)

    @call.def_vmap
    def _(axis_size, in_batched, *arrays):
        axes = tuple(0 if batched else None for batched in in_batched)
        return jax.vmap(lambda *a: local(*static, *a), in_axes=axes)(*arrays), True

    y = call(*arrays)
    return y if summed else y.reshape(lead + y.shape[1:])
