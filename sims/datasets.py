"""Datasets of the simulators as compact host arrays, and their description as plain JSON.

    data = datasets.junction_splits(si.IntersectionConfig(grid_size=50, cell_size=0.4,
                                    seq_len=20), si.IntersectionParams(), seed=0,
                                    sizes={"train": 300, "val": 16, "test": 100})
    spec = datasets.junction_spec(cfg, params, seed=0, sizes=...)   # JSON, e.g. for a bundle
    data = datasets.from_spec(spec)                                   # the same arrays again

A spec is what a trained tracker's bundle records as `provenance["data"]`, so that a later study
(the semantic heads read frozen trackers) rebuilds exactly the sequences the tracker saw without
importing the experiment that trained it.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from dtrack.train import padded_chunks
from sims import intersection as si
from sims import moving_sensor as ms

__all__ = ["UINT8_FIELDS", "INT8_FIELDS", "materialise", "junction_splits", "junction_recording",
           "moving_sensor_splits", "junction_spec", "moving_sensor_spec", "parse_spec",
           "from_spec", "recording_from_spec"]

UINT8_FIELDS = ("visibility", "occupancy", "unoccluded", "dynamic", "layout")
INT8_FIELDS = ("classes",)  # per-cell class codes of a simulator
_KEPT = (*UINT8_FIELDS, *INT8_FIELDS, "ego", "poses", "layout_id")


def materialise(sample: Callable[..., object], *inputs: np.ndarray,
                chunk: int = 64) -> dict[str, np.ndarray]:
    """Run a vmapped simulator `sample(*inputs) -> Sequence` over `inputs` (arrays of one
    leading length N: the keys, and the layout ids where the simulator takes them) in chunks of
    exactly `chunk` rows (the last padded, so the simulator compiles once) and keep the grids as
    uint8 (class maps int8) host arrays. Each sequence depends on its own row only, so the
    padding changes no value."""
    parts: dict[str, list] = {}
    for idx, real in padded_chunks(np.shape(inputs[0])[0], chunk):
        seq = sample(*(x[idx] for x in inputs))
        for name in _KEPT:
            if hasattr(seq, name):
                value = np.asarray(getattr(seq, name))[:real]
                if name in UINT8_FIELDS or name in INT8_FIELDS:
                    value = value.astype(np.uint8 if name in UINT8_FIELDS else np.int8)
                parts.setdefault(name, []).append(value)
    return {k: np.concatenate(v) for k, v in parts.items()}


def _check_sizes(sizes: dict, splits) -> None:
    if set(sizes) - set(splits) or any(int(n) < 0 for n in sizes.values()):
        raise ValueError(f"sizes must map splits of {list(splits)} to counts >= 0, got {sizes}")


# ----------------------------------------------------------------------------- the junction
def junction_splits(cfg: si.IntersectionConfig, params: si.IntersectionParams, seed: int,
                    sizes: dict[str, int]) -> dict[str, dict]:
    """Sequences `0..n-1` of each split of the junction (`sizes`: split -> n; splits 'train',
    'val', 'test'), one chunk shape for all splits so the simulator compiles once."""
    _check_sizes(sizes, ("train", "val", "test"))
    chunk = min(32, max(sizes.values()))
    sample = lambda k: si.sample_batch(k, cfg, params)
    return {s: materialise(sample, si.dataset_keys(seed, s, n), chunk=chunk)
            for s, n in sizes.items()}


def junction_recording(cfg: si.IntersectionConfig, params: si.IntersectionParams, seed: int,
                       split: str, index: int, n_sequences: int) -> dict[str, np.ndarray]:
    """One continuous recording: `n_sequences * cfg.seq_len` frames of the same traffic (one
    burn-in, no reset) from simulator key `index` of `split`, cut into `n_sequences`
    consecutive sequences, arrays `(n_sequences, seq_len, ...)`.

    A hand-labelled stretch of a real log is this (thesis 4.3.4, "the 3 minute long labelled
    dataset"): a few minutes of one scene whose agents reappear across its sequences. With
    `index` = the split's size in `junction_splits`, the recording is none of those sequences
    but follows the same distribution."""
    if n_sequences < 1:
        raise ValueError(f"n_sequences must be >= 1, got {n_sequences}")
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    key = si.dataset_keys(seed, split, index + 1)[index:]
    long = dataclasses.replace(cfg, seq_len=n_sequences * cfg.seq_len)
    data = materialise(lambda k: si.sample_batch(k, long, params), key, chunk=1)
    return {k: v.reshape(n_sequences, cfg.seq_len, *v.shape[2:]) for k, v in data.items()}


# ----------------------------------------------------------------------------- moving sensor
def moving_sensor_splits(cfg: ms.MovingSensorConfig, params: ms.MovingSensorParams, seed: int,
                         sizes: dict[str, int]) -> dict[str, dict]:
    """Train / val / test sequences of the moving-sensor datasets: the validation sequences are
    the training keys after the first `sizes['train']` (the simulator has two key streams,
    train and test)."""
    _check_sizes(sizes, ("train", "val", "test"))
    n_train, n_val, n_test = (int(sizes.get(s, 0)) for s in ("train", "val", "test"))
    chunk = min(64, max(n_train, n_val, n_test))  # one shape: one compilation
    sample = lambda keys: ms.sample_batch(keys, cfg, params)
    train_keys = ms.dataset_keys(seed, "train", n_train + n_val)
    out = {"train": materialise(sample, train_keys[:n_train], chunk=chunk),
           "val": materialise(sample, train_keys[n_train:], chunk=chunk),
           "test": materialise(sample, ms.dataset_keys(seed, "test", n_test), chunk=chunk)}
    return {s: out[s] for s in sizes}


# ----------------------------------------------------------------------------- specs
def _to_json(obj) -> dict:
    return {f.name: (list(v) if isinstance(v := getattr(obj, f.name), tuple) else v)
            for f in dataclasses.fields(obj)}


def _from_json(cls, values: dict, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} fields {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def _spec(simulator: str, cfg, params, seed: int, sizes: dict[str, int]) -> dict:
    return {"simulator": simulator, "seed": int(seed),
            "sizes": {k: int(v) for k, v in sizes.items()}, "config": _to_json(cfg),
            "params": _to_json(params)}


def junction_spec(cfg: si.IntersectionConfig, params: si.IntersectionParams, seed: int,
                  sizes: dict[str, int]) -> dict:
    """JSON description of `junction_splits(cfg, params, seed, sizes)`."""
    return _spec("sims.intersection", cfg, params, seed, sizes)


def moving_sensor_spec(cfg: ms.MovingSensorConfig, params: ms.MovingSensorParams, seed: int,
                       sizes: dict[str, int]) -> dict:
    """JSON description of `moving_sensor_splits(cfg, params, seed, sizes)`."""
    return _spec("sims.moving_sensor", cfg, params, seed, sizes)


_SIMULATORS = {"sims.intersection": (si.IntersectionConfig, si.IntersectionParams,
                                     junction_splits),
               "sims.moving_sensor": (ms.MovingSensorConfig, ms.MovingSensorParams,
                                      moving_sensor_splits)}


def parse_spec(spec: dict):
    """`(config, params, seed, sizes, splits_fn)` of a spec; ValueError naming what is wrong."""
    if not isinstance(spec, dict) or spec.get("simulator") not in _SIMULATORS:
        got = spec.get("simulator") if isinstance(spec, dict) else type(spec).__name__
        raise ValueError(f"data spec: 'simulator' must be one of {sorted(_SIMULATORS)}, got "
                         f"{got!r}")
    missing = {"seed", "sizes", "config", "params"} - set(spec)
    if missing:
        raise ValueError(f"data spec: missing keys {sorted(missing)}")
    cfg_cls, params_cls, fn = _SIMULATORS[spec["simulator"]]
    cfg = _from_json(cfg_cls, spec["config"], "data spec 'config'")
    params = _from_json(params_cls, spec["params"], "data spec 'params'")
    return cfg, params, int(spec["seed"]), dict(spec["sizes"]), fn


def from_spec(spec: dict, sizes: dict[str, int] | None = None) -> dict[str, dict]:
    """The splits a spec describes (`sizes` overrides its split sizes, e.g. fewer sequences:
    sequence i of a split is the same whatever the split's size)."""
    cfg, params, seed, spec_sizes, fn = parse_spec(spec)
    return fn(cfg, params, seed, spec_sizes if sizes is None else sizes)


def recording_from_spec(spec: dict, split: str, n_sequences: int) -> dict[str, np.ndarray]:
    """`junction_recording` of a junction spec, from the first key of `split` that the spec's
    splits do not use."""
    cfg, params, seed, sizes, _ = parse_spec(spec)
    if spec["simulator"] != "sims.intersection":
        raise ValueError(f"recording_from_spec needs a sims.intersection spec, got "
                         f"{spec['simulator']!r}")
    return junction_recording(cfg, params, seed, split, int(sizes[split]), n_sequences)

