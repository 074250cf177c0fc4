"""Native CPU kernel for the narrow convolutions of the tracker cells (opt-in).

XLA:CPU runs a convolution with at most 16 input and output maps on Eigen's generic kernel
(wider ones go to YNNPACK), at a third to a half of what a direct kernel reaches for the 5x5,
8-16-map convolutions of GRU3_VO at 45 x 45 (`python -m experiments.benchmark_tracking`, column
`native_speedup` of table `vs_pytorch`). `dtrack/_native/conv.cc` is such a kernel: a 'same'
NHWC convolution on AVX-512, called from XLA as a typed FFI custom call.

It is compiled on first use with the system's C++ compiler (`$CXX`, else `c++` or `g++`),
`-O3 -march=native`, into `$DTRACK_CACHE_DIR` (default `~/.cache/dtrack`), once per source,
jaxlib version and CPU. Nothing is compiled at import. Where there is no compiler, no AVX-512,
no Linux `/proc/cpuinfo` or the build fails, `available()` is False (with a warning naming the
reason once) and `dtrack.conv` keeps XLA's convolution.

It sums in another order than XLA's kernel, so results agree with it to float rounding only;
that is why it is opt-in (`dtrack.conv.native_kernels()`, or `DTRACK_NATIVE_CONV=1` in the
environment) rather than the default under which the committed results were produced.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
import warnings

import jax
import jax.numpy as jnp
import numpy as np

MAX_FEATURES = 16
"""`conv_same` takes convolutions with at most this many input and output maps."""
MAX_GRADIENT_FEATURES = 32
"""`weight_gradient` takes kernels with at most this many output maps (any number in)."""
TARGET = "dtrack_conv_same"
GRADIENT_TARGET = "dtrack_conv_weight_gradient"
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


def available() -> bool:
    """Whether the kernel can run here (built and registered on the first call)."""
    if "ok" not in _STATE:
        _STATE["ok"], reason = False, None
        flags, cxx = _cpu_flags(), _compiler()
        if platform.system() != "Linux" or platform.machine() != "x86_64":
            reason = f"needs Linux on x86_64, not {platform.system()} on {platform.machine()}"
        elif "avx512f" not in flags:
            reason = "the CPU has no AVX-512"
        elif cxx is None:
            reason = "no C++ compiler ($CXX, c++, g++ or clang++) on PATH"
        else:
            try:
                lib = ctypes.cdll.LoadLibrary(str(_build(cxx, flags)))
                jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.DtrackConvSame),
                                            platform="cpu")
                jax.ffi.register_ffi_target(
                    GRADIENT_TARGET, jax.ffi.pycapsule(lib.DtrackConvWeightGradient),
                    platform="cpu")
                _STATE["ok"] = True
            except Exception as e:  # a failed build must not stop training on XLA's kernel
                reason = f"building it failed: {e}"
        if reason:
            warnings.warn(f"dtrack.native: the native convolution is off ({reason}); "
                          "dtrack.conv uses XLA's", RuntimeWarning, stacklevel=2)
    return _STATE["ok"]


def supports(x_shape, w_shape, dtype) -> bool:
    """Whether `conv_same` takes this convolution: float32, at most MAX_FEATURES maps in and
    out. Static: read at trace time."""
    return (jnp.dtype(dtype) == jnp.float32 and w_shape[2] <= MAX_FEATURES
            and w_shape[3] <= MAX_FEATURES)


def conv_same(x: jax.Array, w: jax.Array, dilation: int) -> jax.Array:
    """Stride-1 'same' convolution, `(..., H, W, C_in)` with `(k, k, C_in, C_out)` ->
    `(..., H, W, C_out)`, zero padding; the same sums as `lax.conv_general_dilated`. Needs
    `available()` and `supports(...)`; no derivative of its own (dtrack.conv's custom VJP
    provides it)."""
    if not supports(x.shape, w.shape, x.dtype):
        raise ValueError(f"dtrack.native.conv_same: needs float32 and at most {MAX_FEATURES} "
                         f"maps in and out, got x {x.shape} {x.dtype}, w {w.shape}")
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(x.shape[:-1] + (w.shape[3],),
                                                         jnp.float32),
                            vmap_method="sequential")
    return call(x, w.astype(jnp.float32), dilation=np.int64(dilation))


def supports_gradient(x_shape, g_shape, dtype) -> bool:
    """Whether `weight_gradient` takes this one: float32, at most MAX_GRADIENT_FEATURES output
    maps. Static: read at trace time."""
    return jnp.dtype(dtype) == jnp.float32 and g_shape[-1] <= MAX_GRADIENT_FEATURES


def weight_gradient(x: jax.Array, g: jax.Array, k: int, dilation: int) -> jax.Array:
    """`dw[a, b, i, o] = sum_{n,y,x} xpad[n, y + a d, x + b d, i] g[n, y, x, o]`, the kernel
    gradient of `conv_same` (and of `dtrack.conv.conv2d`): x `(..., H, W, C_in)`, g
    `(..., H, W, C_out)` -> `(k, k, C_in, C_out)`."""
    if not supports_gradient(x.shape, g.shape, x.dtype) or x.shape[:-1] != g.shape[:-1]:
        raise ValueError(f"dtrack.native.weight_gradient: needs float32, the same leading dims "
                         f"and at most {MAX_GRADIENT_FEATURES} output maps, got x {x.shape} "
                         f"{x.dtype}, g {g.shape}")
    call = jax.ffi.ffi_call(GRADIENT_TARGET, jax.ShapeDtypeStruct(
        (k, k, x.shape[-1], g.shape[-1]), jnp.float32), vmap_method="sequential")
    return call(x, g.astype(jnp.float32), k=np.int64(k), dilation=np.int64(dilation))
