"""Checkpoints of `dtrack.train`: every step verified when it is restored, a damaged one set aside.

A step holds the training state (orbax arrays) and a JSON record: the run's identity (trajectory
settings and the caller's fingerprint), the history, the divergence guard's reference, and the
path, shape, dtype and sha256 of every state leaf. Restoring walks the steps newest first: a step
whose record, arrays or checksums are damaged is reported by name and moved to `<dir>/damaged/`,
and the next older step is tried; a step of another run or model is a clear error, never a
fallback, and so is a folder with no usable step.

In a multi-host run every process calls `save` and `restore` (orbax synchronises them); process 0
alone writes the files and moves damaged steps aside.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import pathlib
import warnings
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

FORMAT = 2
"""Record format. Records without a "format" entry predate checksums and fingerprints; they are
restored with a `CheckpointWarning`, their arrays unverified."""
DAMAGED = "damaged"
"""Subfolder of the checkpoint directory where damaged steps are moved (orbax ignores it)."""


class CheckpointError(ValueError):
    """No step of a checkpoint folder can be restored."""


class CheckpointWarning(UserWarning):
    """A damaged step was set aside, a step was restored without verification, or a step
    written on another device count was resumed."""


class _Damaged(Exception):
    """One step cannot be restored; the message says which part and why."""


@dataclasses.dataclass(frozen=True)
class Restored:
    state: Any
    record: dict
    step: int
    damaged: tuple[str, ...]
    """`'<step>: <reason>'` of every newer step that was damaged and set aside."""


def signature(tree) -> list[list]:
    """`[[path, shape, dtype], ...]` of the leaves of `tree` (arrays or ShapeDtypeStructs)."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [[jax.tree_util.keystr(path), list(np.shape(leaf)), str(np.dtype(leaf.dtype))]
            for path, leaf in flat]


def digests(host_tree) -> list[str]:
    """sha256 of the bytes of every leaf of a host (numpy) tree, in flattening order."""
    return [hashlib.sha256(np.ascontiguousarray(leaf).tobytes()).hexdigest()
            for leaf in jax.tree.leaves(host_tree)]


def _flat_run(run: dict) -> dict:
    """`run` with the fingerprint's fields spelled `fingerprint.<name>`."""
    flat = {k: v for k, v in run.items() if k != "fingerprint"}
    fingerprint = run.get("fingerprint")
    if isinstance(fingerprint, dict):
        flat.update({f"fingerprint.{k}": v for k, v in fingerprint.items()})
    elif "fingerprint" in run:
        flat["fingerprint"] = fingerprint
    return flat


def check_run(record_run: dict, expected: dict, where: str, legacy: bool = False) -> None:
    """ValueError naming every field where a checkpoint's run differs from this one's."""
    got, want = _flat_run(record_run), _flat_run(expected)
    if legacy:  # written before fingerprints: only the trajectory fields can be compared
        want = {k: v for k, v in want.items() if not k.startswith("fingerprint")}
        names = want
    else:
        names = {**want, **got}
    mismatched = {k: (got.get(k), want.get(k)) for k in names if got.get(k) != want.get(k)}
    if mismatched:
        detail = "; ".join(f"{k}: checkpoint {_short(old)} vs now {_short(new)}"
                           for k, (old, new) in mismatched.items())
        raise ValueError(f"checkpoint in {where} comes from a different run ({detail}); "
                         f"resume with the same settings or use a fresh ckpt_dir")


def _short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check_tree(recorded: list, abstract, step: int, where: str) -> None:
    """ValueError naming the first state leaf whose path, shape or dtype differ."""
    want = signature(abstract)
    if recorded == want:
        return
    got = {p: (s, d) for p, s, d in recorded}
    for path, shape, dtype in want:
        if path not in got:
            problem = f"has no leaf {path} (shape {tuple(shape)}), which this run's state has"
        elif got[path] != (shape, dtype):
            problem = (f"holds {path} as {tuple(got[path][0])} {got[path][1]}, this run's "
                       f"initial state as {tuple(shape)} {dtype}")
        else:
            continue
        break
    else:
        extra = sorted(set(got) - {p for p, _, _ in want})
        problem = f"has leaves this run's state lacks: {extra[:3]}"
    raise ValueError(f"checkpoint step {step} in {where} {problem}: it belongs to another model, "
                     f"optimizer or loss aux; resume with the same settings or use a fresh "
                     f"ckpt_dir")


class Checkpoints:
    """Orbax `CheckpointManager` of the state (arrays) and a JSON record, verified on restore."""

    def __init__(self, directory, max_to_keep: int):
        self.directory = pathlib.Path(directory).resolve()
        for parent in (self.directory, *self.directory.parents):
            if parent.exists():
                if not parent.is_dir():
                    raise NotADirectoryError(f"ckpt_dir {self.directory}: {parent} is a file, "
                                             f"not a folder")
                break
        options = ocp.CheckpointManagerOptions(
            create=True, preservation_policy=ocp.checkpoint_managers.LatestN(n=max_to_keep),
            multiprocessing_options=ocp.options.MultiprocessingOptions(primary_host=0))
        self.manager = ocp.CheckpointManager(self.directory, options=options)
        self.last_saved = self.manager.latest_step()

    # ------------------------------------------------------------------------- restore
    def restore(self, abstract_state, run_id: dict, max_step: int) -> Restored | None:
        """The newest good step, checked against `run_id`; None if the folder holds no step.

        Raises ValueError for a step of another run or model or past `max_step` (the budget),
        CheckpointError when every step is damaged. Damaged newer steps are set aside (with a
        `CheckpointWarning`) only once a good one is found.
        """
        steps = sorted(self.manager.all_steps(), reverse=True)
        if not steps:
            return None
        damaged = []
        for step in steps:
            try:
                state, record = self._restore_step(step, abstract_state, run_id)
            except _Damaged as err:
                damaged.append(f"{step}: {err}")
                continue
            if step > max_step:
                raise ValueError(
                    f"checkpoint in {self.directory} is at step {step}, past this run's budget "
                    f"steps={max_step}: it would be reported as a {max_step}-step run; ask for "
                    f"steps >= {step} to use it (or to train on), or use a fresh ckpt_dir")
            self._set_aside(damaged)
            self.last_saved = step
            return Restored(state, record, step, tuple(damaged))
        raise CheckpointError(
            f"no usable checkpoint in {self.directory}: "
            + "; ".join(f"step {d}" for d in damaged)
            + ". Move the folder aside (or delete it) to train from scratch")

    def _restore_step(self, step: int, abstract_state, run_id: dict):
        record = self._record(step)
        legacy = record.get("format") is None
        check_run(record["run"], run_id, str(self.directory), legacy)
        if not legacy:
            _check_tree(record.get("tree"), abstract_state, step, str(self.directory))
        try:
            state = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state))).state
        except Exception as err:  # noqa: BLE001 (tensorstore / orbax raise many types)
            what = ("its arrays cannot be read" if not legacy else
                    "its arrays do not restore against this run's initial state (another model, "
                    "optimizer or loss aux, or damaged files)")
            raise _Damaged(f"{what} ({type(err).__name__}: {_first_line(err)})") from None
        if legacy:
            warnings.warn(f"checkpoint step {step} in {self.directory} predates checksums and "
                          f"run fingerprints: restored without verifying its arrays, data, "
                          f"schedule or model", CheckpointWarning, stacklevel=4)
            return state, record
        self._verify(step, state, record)
        return state, record

    def _record(self, step: int) -> dict:
        try:
            record = self.manager.restore(step, args=ocp.args.Composite(
                record=ocp.args.JsonRestore())).record
        except Exception as err:  # noqa: BLE001
            raise _Damaged(f"its record (settings, history, checksums) is unreadable "
                           f"({type(err).__name__}: {_first_line(err)})") from None
        if not (isinstance(record, dict) and isinstance(record.get("run"), dict)
                and isinstance(record.get("history"), dict)):
            raise _Damaged("its record lacks the run settings or the history")
        if record.get("format") not in (None, FORMAT):
            raise _Damaged(f"its record has unknown format {record.get('format')!r}")
        if record.get("format") == FORMAT and not (isinstance(record.get("tree"), list)
                                                   and isinstance(record.get("sha256"), list)):
            raise _Damaged("its record lacks the leaf signature or checksums")
        return record

    def _verify(self, step: int, state, record: dict) -> None:
        got = digests(jax.device_get(state))
        want = record["sha256"]
        if len(got) != len(want):
            raise _Damaged(f"its record lists {len(want)} checksums for {len(got)} arrays")
        for (path, _, _), a, b in zip(record["tree"], got, want):
            if a != b:
                raise _Damaged(f"{path} fails its sha256 check (the data files changed on disk)")

    def _set_aside(self, damaged: list[str]) -> None:
        if not damaged:
            return
        moved, writer = [], jax.process_index() == 0
        for entry in damaged:
            step = entry.split(":", 1)[0]
            dest = self.directory / DAMAGED / step
            k = 1
            while dest.exists():
                k += 1
                dest = self.directory / DAMAGED / f"{step}-{k}"
            if writer:
                dest.parent.mkdir(exist_ok=True)
                (self.directory / step).rename(dest)
            moved.append(f"step {entry} (moved to {dest})")
        if jax.process_count() > 1:  # the others wait for process 0's moves
            from jax.experimental import multihost_utils
            multihost_utils.sync_global_devices("dtrack.checkpoints.set_aside")
        self.manager.reload()
        warnings.warn(f"damaged checkpoint in {self.directory}: " + "; ".join(moved)
                      + f"; resuming from step {self.manager.latest_step()}",
                      CheckpointWarning, stacklevel=3)

    # ------------------------------------------------------------------------- save
    def save(self, step: int, state, record: dict) -> None:
        if step == self.last_saved:
            return
        host = jax.device_get(state)
        # Deep copy: the JSON is written in the background while the host history grows.
        record = {**copy.deepcopy(record), "format": FORMAT, "tree": signature(host),
                  "sha256": digests(host)}
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record)))
        self.last_saved = step

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def _first_line(err: BaseException, limit: int = 200) -> str:
    text = str(err).strip().splitlines()[0] if str(err).strip() else ""
    return text if len(text) <= limit else text[:limit - 3] + "..."
