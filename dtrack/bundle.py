"""Trained-tracker bundles: one folder that holds everything a robot needs to run a tracker.

    path = bundle.save("runs/gru3_vo", cfg, fit.params, step_period=0.1,
                       provenance=bundle.fit_provenance(fit, data="dataset2"), scan=laser)
    b = bundle.load("runs/gru3_vo")          # in any process; the architecture comes from the json
    state, probs = dt.step(b.cfg, b.params, dt.init_state(b.cfg), obs, ego)

A bundle is `bundle.json` (the config, the filter's clock, provenance and a manifest of every
parameter leaf with its sha256) next to `params.npz` (the leaves, keyed by '/'-joined tree paths).
docs/bundles.md describes every key and the compatibility rule.
"""
from __future__ import annotations

import ctypes
import dataclasses
import errno
import hashlib
import importlib.metadata
import io
import json
import math
import os
import pathlib
import shutil
import uuid
import zipfile
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dtrack import filter as dt
from dtrack.configs import LayerSpec, TrackerConfig
from dtrack.scan import ScanConfig

__all__ = ["FORMAT", "FORMAT_VERSION", "READABLE_VERSIONS", "Bundle", "save", "load",
           "fit_provenance", "config_to_json", "config_from_json"]

FORMAT = "dtrack-bundle"
FORMAT_VERSION = 1
READABLE_VERSIONS = (1,)
_JSON, _NPZ = "bundle.json", "params.npz"


@dataclasses.dataclass(frozen=True, eq=False)  # eq=False: params hold arrays
class Bundle:
    """A loaded bundle."""

    cfg: TrackerConfig
    """The tracker architecture (hashable, static under jit)."""
    params: dict
    """Parameters, the same pytree as `dt.init_params(key, cfg)`, float32 jax arrays."""
    step_period: float
    """Seconds between filter steps the tracker was trained at."""
    scan: ScanConfig | None
    """The laser of the training data (informational; the robot passes its own)."""
    provenance: dict
    """Free JSON: data, steps, validation loss, command, package version."""
    path: pathlib.Path
    """The bundle folder it was loaded from."""


# ----------------------------------------------------------------------------- configs <-> JSON
def config_to_json(cfg: TrackerConfig) -> dict:
    """The TrackerConfig as plain JSON: layers a list of dicts, tuples as lists."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _dataclass_from_json(cls, data: dict, what: str):
    if not isinstance(data, dict):
        raise ValueError(f"'{what}' must be a JSON object, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:  # written by a newer dtrack whose configs have fields this one lacks
        raise ValueError(f"'{what}' has fields this dtrack does not know: {unknown}")
    return cls(**{k: _tuples(v) for k, v in data.items()})


def config_from_json(data: dict) -> TrackerConfig:
    """Inverse of `config_to_json`: an equal, hashable TrackerConfig."""
    fields = dict(data) if isinstance(data, dict) else data
    if isinstance(fields, dict) and isinstance(fields.get("layers"), list):
        fields["layers"] = [_dataclass_from_json(LayerSpec, l, "tracker.layers[]")
                            for l in fields["layers"]]
    return _dataclass_from_json(TrackerConfig, fields, "tracker")


def _scan_to_json(scan: ScanConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(scan)))


# ----------------------------------------------------------------------------- params <-> leaves
def _key_name(k) -> str:
    for attr in ("key", "idx", "name"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    raise ValueError(f"unsupported pytree key {k!r} in params")


def _leaves(tree) -> list[tuple[str, Any]]:
    """`[(path, leaf)]` in flattening order, paths '/'-joined ('layers/0/w_gates')."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        names = [_key_name(k) for k in path]
        if any("/" in n for n in names):
            raise ValueError(f"params key {names} contains '/', which bundles use as separator")
        out.append(("/".join(names), leaf))
    return out


def _reference(cfg: TrackerConfig):
    """The params `cfg` needs, as shapes: `(treedef, [(path, ShapeDtypeStruct)])`."""
    ref = jax.eval_shape(lambda: dt.init_params(jax.random.key(0), cfg))
    return jax.tree_util.tree_structure(ref), _leaves(ref)


def _check_match(cfg: TrackerConfig, got: list[tuple[str, tuple, str]], where: str) -> None:
    """Raises ValueError naming the first leaf whose path, shape or dtype differs from `cfg`'s."""
    want = [(p, tuple(s.shape), str(s.dtype)) for p, s in _reference(cfg)[1]]
    got_paths, want_paths = {g[0] for g in got}, {w[0] for w in want}
    for p, shape, dtype in want:
        if p not in got_paths:
            raise ValueError(f"{where}: no leaf {p!r}, which model {cfg.name!r} needs "
                             f"(shape {shape}); the params are not those of this config")
    for p, shape, dtype in got:
        if p not in want_paths:
            raise ValueError(f"{where}: leaf {p!r} (shape {shape}) is not a parameter of model "
                             f"{cfg.name!r}; the params are not those of this config")
    shapes = {p: (s, d) for p, s, d in got}
    for p, shape, dtype in want:
        if shapes[p] != (shape, dtype):
            raise ValueError(f"{where}: leaf {p!r} has shape {shapes[p][0]} {shapes[p][1]} but "
                             f"model {cfg.name!r} needs {shape} {dtype}")


def _check_finite(leaves: dict[str, np.ndarray], where: str) -> None:
    """ValueError naming the first leaf holding NaN or inf: a tracker with them is broken."""
    for p, a in leaves.items():
        if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
            raise ValueError(f"{where}: leaf {p!r} holds {a.size - np.isfinite(a).sum()} NaN or "
                             f"infinite values; a tracker with them predicts nothing")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ----------------------------------------------------------------------------- save
def _package_version() -> str:
    try:
        return importlib.metadata.version("predictive-sensing")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _plain(x):
    """JSON-ready copy of provenance: NumPy scalars/arrays to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic, jax.Array)):
        return _plain(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def fit_provenance(result, **extra) -> dict:
    """Provenance from a `dtrack.train.FitResult`: steps, best step and validation loss, plus
    any `extra` keys (data set, command line...)."""
    return {"steps": int(result.steps_run), "best_step": int(result.best_step),
            "best_val_loss": float(result.best_val), "stopped_early": bool(result.stopped_early),
            **extra}


def _fsync_dir(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write(path: pathlib.Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _npz_bytes(leaves: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **leaves)
    return buf.getvalue()


def _exchange(a: pathlib.Path, b: pathlib.Path) -> bool:
    """Atomically swap two folders (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _replace(tmp: pathlib.Path, path: pathlib.Path) -> None:
    """Moves the complete bundle `tmp` to `path`, replacing an existing bundle there."""
    if not path.exists():
        os.rename(tmp, path)
    elif _exchange(tmp, path):  # path now holds the new bundle, tmp the old one
        shutil.rmtree(tmp)
    else:  # no atomic exchange: a kill between the renames leaves the old bundle as `old`
        old = path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(path, old)
        os.rename(tmp, path)
        shutil.rmtree(old)
    _fsync_dir(path.parent)


def save(path, cfg: TrackerConfig, params, *, step_period: float,
         provenance: dict | None = None, scan: ScanConfig | None = None) -> pathlib.Path:
    """Writes the bundle folder `path` (bundle.json + params.npz) and returns it.

    Args:
      cfg: the architecture; `params` must be exactly its pytree (checked against
        `dt.init_params`'s shapes).
      step_period: seconds between filter steps of the training data (> 0).
      provenance: free JSON (data, steps, validation loss, command); the package version is
        added as `package_version`. Non-finite floats are stored as null.
      scan: the laser the tracker was trained on (informational).
    The folder is written as a temporary sibling and moved into place only when complete, so a
    killed save leaves the old bundle or the new one. An existing folder that is not a bundle is
    never replaced.
    """
    path = pathlib.Path(path)
    if not isinstance(cfg, TrackerConfig):
        raise ValueError(f"cfg must be a TrackerConfig, got {type(cfg).__name__}")
    step_period = float(step_period)
    if not (math.isfinite(step_period) and step_period > 0):
        raise ValueError(f"step_period must be a positive finite number of seconds, got "
                         f"{step_period}")
    if scan is not None and not isinstance(scan, ScanConfig):
        raise ValueError(f"scan must be a dtrack.scan.ScanConfig or None, got {type(scan)}")
    if path.exists() and not (path.is_dir() and ((path / _JSON).is_file()
                                                 or not any(path.iterdir()))):
        raise ValueError(f"{path} exists and is not a bundle folder; refusing to replace it")
    leaves = {p: np.asarray(leaf) for p, leaf in _leaves(params)}
    _check_match(cfg, [(p, a.shape, str(a.dtype)) for p, a in leaves.items()], "params")
    _check_finite(leaves, "params")
    npz = _npz_bytes(leaves)
    prov = {**_plain(dict(provenance or {})), "package_version": _package_version()}
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tracker": config_to_json(cfg),
        "step_period": step_period,
        "scan": None if scan is None else _scan_to_json(scan),
        "provenance": prov,
        "params": {"file": _NPZ, "sha256": _sha256(npz), "leaves": [
            {"path": p, "shape": list(a.shape), "dtype": str(a.dtype),
             "sha256": _sha256(np.ascontiguousarray(a).tobytes())} for p, a in leaves.items()]},
    }
    try:
        text = json.dumps(doc, indent=2, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"provenance must be plain JSON (dicts, lists, str, numbers): {e}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        _write(tmp / _NPZ, npz)
        _write(tmp / _JSON, (text + "\n").encode())
        _fsync_dir(tmp)
        _replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


# ----------------------------------------------------------------------------- load
def _read_json(path: pathlib.Path) -> dict:
    where = path / _JSON
    try:
        doc = json.loads(where.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{where}: not a text file ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{where}: not a dtrack bundle (format {got!r}, expected {FORMAT!r})")
    version = doc.get("format_version")
    if version not in READABLE_VERSIONS:
        raise ValueError(f"{where}: format_version {version!r} is not supported; this dtrack "
                         f"({_package_version()}) reads format versions "
                         f"{', '.join(map(str, READABLE_VERSIONS))}")
    return doc


def _manifest(doc: dict, where: pathlib.Path) -> tuple[str, list[dict]]:
    try:
        params = doc["params"]
        entries = [dict(path=str(e["path"]), shape=tuple(int(s) for s in e["shape"]),
                        dtype=str(e["dtype"]), sha256=str(e["sha256"]))
                   for e in params["leaves"]]
        return str(params["sha256"]), entries
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where}: malformed 'params' manifest ({type(e).__name__}: {e})") \
            from None


def _read_leaves(npz_path: pathlib.Path, file_sha: str, entries: list[dict]) -> dict:
    raw = npz_path.read_bytes()
    try:
        zf = zipfile.ZipFile(io.BytesIO(raw))
    except (zipfile.BadZipFile, NotImplementedError, ValueError, OSError, EOFError) as e:
        # NotImplementedError: zipfile's answer to a damaged version or flags field
        raise ValueError(f"{npz_path}: truncated or not an npz archive ({e})") from None
    members = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
    extra = sorted(members - {e["path"] for e in entries})
    if extra:
        raise ValueError(f"{npz_path}: holds leaves the manifest does not list: {extra}")
    arrays = {}
    for e in entries:
        p = e["path"]
        if p not in members:
            raise ValueError(f"{npz_path}: leaf {p!r} listed in {_JSON} is missing")
        try:
            a = np.lib.format.read_array(io.BytesIO(zf.read(p + ".npy")), allow_pickle=False)
        except zipfile.BadZipFile as err:  # zip's own CRC-32 caught the corruption first
            raise ValueError(f"{npz_path}: checksum mismatch in leaf {p!r}, the params are "
                             f"corrupt ({err})") from None
        except (ValueError, OSError, EOFError, NotImplementedError, zlib.error) as err:
            raise ValueError(f"{npz_path}: leaf {p!r} is unreadable ({err})") from None
        if (tuple(a.shape), str(a.dtype)) != (e["shape"], e["dtype"]):
            raise ValueError(f"{npz_path}: leaf {p!r} is {a.shape} {a.dtype} but {_JSON} says "
                             f"{e['shape']} {e['dtype']}")
        if _sha256(np.ascontiguousarray(a).tobytes()) != e["sha256"]:
            raise ValueError(f"{npz_path}: checksum mismatch in leaf {p!r} (sha256 differs from "
                             f"{_JSON}), the params are corrupt")
        arrays[p] = a
    _check_finite(arrays, str(npz_path))
    if _sha256(raw) != file_sha:
        raise ValueError(f"{npz_path}: sha256 of the file differs from {_JSON} although every "
                         f"leaf verifies; the archive was rewritten")
    return arrays


def _step_period(doc: dict, where: pathlib.Path) -> float:
    value = doc.get("step_period")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f"{where}: step_period must be a positive finite number of seconds, got "
                         f"{value!r}")
    return float(value)


def load(path) -> Bundle:
    """Reads and verifies the bundle folder `path`; raises ValueError naming the file and the
    problem (missing files, wrong format or version, bad JSON, corrupt or mismatched params)."""
    path = pathlib.Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: no bundle folder there")
    for name in (_JSON, _NPZ):
        if not (path / name).is_file():
            raise ValueError(f"{path / name}: missing; a bundle folder holds {_JSON} and {_NPZ}")
    where = path / _JSON
    doc = _read_json(path)
    try:
        cfg = config_from_json(doc.get("tracker"))
        scan = None if doc.get("scan") is None else _dataclass_from_json(
            ScanConfig, doc["scan"], "scan")
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: invalid config: {e}") from None
    step_period = _step_period(doc, where)
    provenance = doc.get("provenance") or {}
    if not isinstance(provenance, dict):
        raise ValueError(f"{where}: 'provenance' must be a JSON object")
    file_sha, entries = _manifest(doc, where)
    _check_match(cfg, [(e["path"], e["shape"], e["dtype"]) for e in entries], str(path / _NPZ))
    arrays = _read_leaves(path / _NPZ, file_sha, entries)
    treedef, ref = _reference(cfg)
    params = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(arrays[p]) for p, _ in ref])
    return Bundle(cfg=cfg, params=params, step_period=step_period, scan=scan,
                  provenance=provenance, path=path)
