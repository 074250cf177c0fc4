"""The fault count: runs the fault-and-fuzz suite (tests/test_faults.py, tests/test_fuzz.py) and
counts its bad inputs and injected faults by outcome, then measures the divergence guard's margin
on the training histories at hand. The README's reliability section quotes its output.

    python -m experiments.faults            # default cases, ~2 min on 2 CPU cores
    python -m experiments.faults --slow     # plus the slow ones: SIGKILL of experiment smoke
                                            # runs, CLI runs end to end (~10 min more)

Outcomes (tests/faultlib.py): a clear error naming the argument, flag or file; handled (a
fallback, a warning or a correct result); a fault survived with a bit-identical resume. A failed
test is a silent-wrong result or a crash inside a library. Guard margin: for every training
history found (committed `results/*/*/metrics.json`, checkpoint records under `checkpoints/`),
the largest window-mean loss and gradient norm over the first step's (the guard's reference,
`dtrack.train.TrainConfig.max_loss_ratio` / `max_grad_ratio`), or over the first window for
records written before the guard kept the first step.
"""
from __future__ import annotations

import collections
import dataclasses
import glob
import json
import pathlib
import subprocess
import sys
import tempfile

import tyro

from dtrack import train

ROOT = pathlib.Path(__file__).resolve().parents[1]
SUITE = ("tests/test_faults.py", "tests/test_fuzz.py")
OUTCOMES = {"error": "clear error naming the argument, flag or file",
            "handled": "handled: fallback, warning or correct result",
            "survived": "fault survived, resumed bit-identical (nothing lost)"}


@dataclasses.dataclass(frozen=True)
class Config:
    slow: bool = False
    """Also run the slow cases (end-to-end kills and CLI runs of the experiment smoke presets)."""
    report: str | None = None
    """Write the full ledger (every case) as JSON to this file."""
    histories: tuple[str, ...] = ("results/*/*/metrics.json", "checkpoints/**/record/metadata")
    """Globs (from the repository root) of the training histories for the guard margin."""


def run_suite(slow: bool, report: pathlib.Path) -> tuple[dict, int]:
    """Runs pytest on the suite with the ledger written to `report`; (ledger, pytest status)."""
    cmd = [sys.executable, "-m", "pytest", *SUITE, "-q", "-n", "0", "-p", "no:cacheprovider",
           f"--fault-report={report}", *(["--slow"] if slow else [])]
    status = subprocess.run(cmd, cwd=ROOT).returncode
    ledger = json.loads(report.read_text()) if report.exists() else {"counts": {}, "cases": [],
                                                                     "failed_tests": None}
    return ledger, status


def _histories(doc, where: str):
    """(where, history, guard) of every training history inside a JSON document."""
    if isinstance(doc, dict):
        if isinstance(doc.get("history"), dict):
            yield where, doc["history"], doc.get("guard")
        elif isinstance(doc.get("train/loss"), list):
            yield where, doc, None
        else:
            for k, v in doc.items():
                yield from _histories(v, f"{where}/{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _histories(v, f"{where}[{i}]")


def _best_losses(doc) -> list[float]:
    if isinstance(doc, dict):
        return [v for k, v in doc.items() if k == "best_val_loss" and isinstance(v, float)] + [
            x for v in doc.values() for x in _best_losses(v)]
    if isinstance(doc, list):
        return [x for v in doc for x in _best_losses(v)]
    return []


def guard_margins(patterns) -> dict:
    """Largest ratio of a logged window to the guard's reference over every history found."""
    rows, best = [], {}
    for pattern in patterns:
        for path in sorted(glob.glob(str(ROOT / pattern), recursive=True)):
            doc = json.loads(pathlib.Path(path).read_text())
            rel = str(pathlib.Path(path).resolve()).removeprefix(f"{ROOT}/")
            found = list(_histories(doc, rel))
            if not found and _best_losses(doc):
                best[rel] = max(_best_losses(doc))
            for where, history, guard in found:
                loss, grad = history.get("train/loss") or [], history.get("train/grad_norm") or []
                if not loss:
                    continue
                ref = guard or {"step": history["train_step"][0], "loss": loss[0],
                                "grad_norm": grad[0] if grad else None}
                rows.append({"where": where, "windows": len(loss), "reference_step": ref["step"],
                             "loss_ratio": max(loss) / ref["loss"] if ref["loss"] > 0 else None,
                             "grad_ratio": (max(grad) / ref["grad_norm"]
                                            if grad and ref["grad_norm"] else None)})
    # Checkpoint records repeat the history of earlier steps: keep each run's newest.
    latest = {}
    for row in sorted(rows, key=lambda r: r["windows"]):
        run = row["where"].rsplit("/", 3)[0] if row["where"].endswith("record/metadata") \
            else row["where"]
        latest[run] = row
    rows = list(latest.values())
    worst = {k: max((r[k] for r in rows if r[k] is not None), default=None)
             for k in ("loss_ratio", "grad_ratio")}
    return {"histories": rows, "largest": worst, "best_losses_only": best,
            "bounds": {"loss_ratio": train.TrainConfig.max_loss_ratio,
                       "grad_ratio": train.TrainConfig.max_grad_ratio}}


def main(cfg: Config) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        report = pathlib.Path(cfg.report or pathlib.Path(tmp) / "faults.json")
        ledger, status = run_suite(cfg.slow, report)
    counts = collections.Counter(ledger.get("counts", {}))
    total = sum(counts.values())
    print(f"\nfault suite ({'default + slow' if cfg.slow else 'default'} cases), "
          f"pytest exit status {status}")
    print(f"{total:5d}  bad inputs and faults tried")
    for outcome, meaning in OUTCOMES.items():
        print(f"{counts.get(outcome, 0):5d}  {meaning}")
    print(f"{ledger.get('failed_tests')!s:>5}  failed (a silent-wrong result or a crash)")
    areas = collections.defaultdict(collections.Counter)
    for case in ledger.get("cases", []):
        areas[case["area"]][case["outcome"]] += 1
    for area, c in sorted(areas.items()):
        print(f"       {area:12s} " + ", ".join(f"{c[o]} {o}" for o in OUTCOMES if c[o]))
    margins = guard_margins(cfg.histories)
    print(f"\ndivergence guard: stops above {margins['bounds']['loss_ratio']:g} x the first "
          f"step's loss or {margins['bounds']['grad_ratio']:g} x its gradient norm")
    print(f"  {len(margins['histories'])} training histories found; largest window / reference: "
          f"loss {margins['largest']['loss_ratio']}, gradient norm "
          f"{margins['largest']['grad_ratio']}")
    if margins["best_losses_only"]:
        print(f"  {len(margins['best_losses_only'])} committed metrics.json hold best losses "
              f"only (no history); largest best_val_loss "
              f"{max(margins['best_losses_only'].values()):.3g}")
    summary = {"status": status, "counts": dict(counts), "total": total,
               "failed_tests": ledger.get("failed_tests"), "guard": margins}
    if status != 0:
        raise SystemExit(status)
    return summary


if __name__ == "__main__":
    main(tyro.cli(Config, prog="python -m experiments.faults", description=__doc__))
