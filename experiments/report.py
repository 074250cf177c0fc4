"""Markdown results tables built from the committed `results/<experiment>/<preset>/metrics.json`.

    python -m experiments.report            # print every table
    python -m experiments.report --write    # rewrite the tables in README.md and docs/*.md
    python -m experiments.report --check    # exit 1, naming each stale table, if a file differs

A table named NAME sits in a markdown file between `<!-- report:NAME -->` and
`<!-- /report:NAME -->`; `--write` replaces the text between the markers with what `TABLES[NAME]`
builds. Every metric is read from metrics.json (format: docs/results_format.md). Only the thesis's
reference values are typed here, as constants naming the thesis figure or table they come from.
Curves, rows or columns absent from a metrics.json are left out of the table; a missing
metrics.json gives a one-line note instead of a table.

This module imports only the standard library, so it runs in well under a second.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import re
import sys
from typing import Callable

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"

# ----------------------------------------------------------------------------------------------
# Thesis reference values ("Predictive Sensing for Field Robotics", J. Dequaire, Oxford).

# Table 3.1: F1 at 25 matched landmarks. DAP cannot be applied to a new route (Scenarios II, III).
THESIS_TABLE_3_1 = {"scenario_I": {"bow": 0.949, "dap": 0.939},
                    "scenario_II": {"bow": 0.915},
                    "scenario_III": {"bow": 0.799}}

# Table 4.1: IoU per class (background, pedestrian, cyclist, vehicle) and global.
THESIS_TABLE_4_1 = {
    "GRU3DilConvBias_48": {"background": 0.90, "pedestrian": 0.94, "cyclist": 0.58, "vehicle": 0.98,
                           "global": 0.93},
    "GRU3DilConv_48": {"background": 0.82, "pedestrian": 0.91, "cyclist": 0.55, "vehicle": 0.97,
                       "global": 0.89},
    "GRU3DilConvBias_16": {"background": 0.85, "pedestrian": 0.84, "cyclist": 0.35, "vehicle": 0.86,
                           "global": 0.81},
    "GRU3DilConvBias_48_no_pretraining": {"background": 0.93, "pedestrian": 0.66, "cyclist": 0.10,
                                          "vehicle": 0.66, "global": 0.62},
}

# Section 4.3.5 (results, binary static/dynamic semantics): dynamic-object F1 with and without static biases.
THESIS_BINARY_DYNAMIC_F1 = {"GRU3DilConvBias_48": 0.92, "GRU3DilConv_48": 0.91}

# Fig 4.8 plots F1 over the blanked horizon without printing numbers; its findings, in words.
THESIS_FIG_4_8 = ("GRUs give the largest gain over the RNNs, more RNN capacity does not help, "
                  "dropping the encoder helps, dilation matches dense kernels with ~3x fewer "
                  "parameters, and every deep model beats the model-free tracker")

# Fig 5.12 (Dataset 1) and Fig 5.15 (Dataset 2), right panels: F1 over the blanked steps, read
# from the plots (the thesis prints no numbers).
THESIS_FIG_5_12_5_15 = {
    "dataset1": {"GRU3_VO": "near 1 (Fig 5.12)", "GRU3_no_VO": "near 0 (Fig 5.12)"},
    "dataset2": {"GRU3_VO": "high (Fig 5.15)", "GRU3_no_VO": "near 0 (Fig 5.15)"},
}

# Fig 5.17 (Oxford drive, right panel): the thesis's finding, in words.
THESIS_FIG_5_17 = {"mean": "VO above no_VO (Fig 5.17)", "std": "VO below no_VO (Fig 5.17)"}

# Sections 6.4.2-6.4.4 (RoadLayouts and real layouts): the thesis's findings, in words (its figures
# print no numbers).
THESIS_CHAPTER_6 = {"Baseline": "below the informed models",
                    "StaticBiases": "worst on unseen layouts (overfits)",
                    "DynamicBiases": "above Baseline",
                    "DynamicKernels": "above Baseline, best at multi-modal junctions"}

# Section 4.2.4 (network training, timing): one filter step and a 3 s forward prediction, GTX Titan, 100 x 100 grid.
THESIS_FILTER_STEP_MS = 4.0
THESIS_PREDICT_3S_MS = 130.0

# ----------------------------------------------------------------------------------------------
# Reading metrics.json


def load(experiment: str, preset: str = "quick") -> dict | None:
    path = RESULTS / experiment / preset / "metrics.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def num(x, digits: int = 3, signed: bool = False) -> str:
    if x is None or isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return "-"
    return f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"


def pm(mean, spread, digits: int = 3, signed: bool = False) -> str:
    if mean is None:
        return "-"
    if spread is None:
        return num(mean, digits, signed)
    return f"{num(mean, digits, signed)} ± {num(spread, digits)}"


def seconds(x) -> str:
    if not isinstance(x, (int, float)):
        return "-"
    if x < 1.0:
        return f"{x * 1000:.0f} ms"
    return f"{x:.2f} s" if x < 10 else f"{x:.1f} s"


def get(d, *keys):
    """d[k0][k1]..., or None where any level is absent."""
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


LOCATION_FLAGS = ("--out", "--ckpt-root")
"""Flags that only say where a run writes its results and checkpoints (`experiments.reproduce`
points them at a scratch folder); they change no number, so the tables leave them out."""


def command_of(m: dict) -> str:
    """The metrics.json command as a reader retypes it: an interpreter path (`.venv/bin/python`)
    shown as `python`, and the `LOCATION_FLAGS` with their folders left out."""
    command = re.sub(r"^\S*/python3?(?= )", "python", str(m.get("command", "?")))
    flags = "|".join(map(re.escape, LOCATION_FLAGS))
    return re.sub(rf" (?:{flags})(?:=| )\S+", "", command)


def command_line(m: dict, path: str) -> str:
    return f"Command: `{command_of(m)}` (writes `{path}`)."


def block(m: dict | None, path: str, body: Callable[[dict], str], note: str = "") -> str:
    if m is None:
        return f"No results yet: `{path}` is missing."
    text = body(m)
    head = command_line(m, path)
    if not text.startswith("|") and "\n\n" in text:  # a caption before the table joins the command line
        caption, text = text.split("\n\n", 1)
        head += " " + caption
    if note:
        head += " " + note
    return "\n".join([head, "", text])


def ordered(keys, preferred: list[str]) -> list[str]:
    keys = list(dict.fromkeys(keys))
    return [k for k in preferred if k in keys] + [k for k in keys if k not in preferred]


def curve_means(c: dict | None) -> tuple[float | None, float | None]:
    """Mean F1 over the shown and over the blanked steps of one curve."""
    if not c:
        return None, None
    f1, blanked = c.get("f1_mean", []), c.get("blanked", [])
    shown = [v for v, b in zip(f1, blanked) if not b and v is not None]
    hidden = [v for v, b in zip(f1, blanked) if b and v is not None]
    mean = lambda xs: sum(xs) / len(xs) if xs else None  # noqa: E731
    return mean(shown), mean(hidden)


# ----------------------------------------------------------------------------------------------
# Tables

MOVING_MODELS = ["GRU3_VO", "GRU3_no_VO", "last_observed", "last_observed_warped"]


def moving_sensor() -> str:
    path = "results/moving_sensor/quick/metrics.json"

    def body(m):
        curves, tables = m.get("curves", {}), m.get("tables", {})
        datasets = ordered([k.split("/")[0] for k in curves], ["dataset1", "dataset2"])
        rows = []
        for ds in datasets:
            models = ordered([k.split("/", 1)[1] for k in curves if k.startswith(ds + "/")], MOVING_MODELS)
            for model in models:
                c = curves[f"{ds}/{model}"]
                shown_c, blanked_c = curve_means(c)
                shown = get(tables, "shown_mean_f1", ds, model)
                blanked = get(tables, "blanked_mean_f1", ds, model)
                last = pm(c["f1_mean"][-1], c["f1_std"][-1]) if c.get("f1_mean") else "-"
                thesis = get(THESIS_FIG_5_12_5_15, ds, model) or "-"
                rows.append([ds, model, num(shown if shown is not None else shown_c),
                             num(blanked if blanked is not None else blanked_c), last, thesis])
        return table(["dataset", "model", "mean F1, shown steps", "mean F1, blanked steps",
                      "F1 at the last step (mean ± std)", "thesis"], rows)

    return block(load("moving_sensor"), path, body,
                 "Simulated Datasets 1 and 2, generated as the thesis generates its own (section 5.3.1), "
                 "at a smaller scale than the thesis's (docs/chapter5.md).")


INTERSECTION_ORDER = ["RNN16_encoder", "RNN48_encoder", "RNN48", "RNN48_split", "GRU3_16_ker3",
                      "GRU3_16_ker5", "GRU3_16_ker7", "GRU3DilConv_16", "GRU3DilConv_16_A",
                      "GRU3DilConvBias_16", "GRU3DilConv_48", "GRU3DilConvBias_48",
                      "model_free_tracker", "last_observed"]
INTERSECTION_NOTE = ("A simulated junction stands in for the thesis's Oxford junction data. "
                     f"Thesis Fig 4.8 (curves, no printed numbers): {THESIS_FIG_4_8}.")


def _intersection(preset: str) -> str:
    path = f"results/static_intersection/{preset}/metrics.json"

    def body(m):
        curves, t = m.get("curves", {}), m.get("tables", {})
        names = ordered([k.split("/", 1)[1] for k in curves if k.startswith("intersection/")], INTERSECTION_ORDER)
        rows = []
        for name in names:
            shown_c, blanked_c = curve_means(curves.get(f"intersection/{name}"))
            blanked = get(t, "blanked_mean_f1", name)
            blanked = blanked if isinstance(blanked, (int, float)) else blanked_c
            horizon = get(t, "f1_by_horizon", name)
            beats = get(t, "beats_model_free_beyond_step_1", name)
            params = get(t, "params", name)
            rows.append([name.replace("_", " ") if name in ("model_free_tracker", "last_observed") else name,
                         f"{params:,}" if isinstance(params, int) else "-",
                         str(get(t, "steps_run", name) or "-"), num(blanked),
                         num(horizon[-1]) if isinstance(horizon, list) and horizon else "-",
                         "-" if beats is None else ("yes" if beats else "no")])
        return table(["model", "parameters", "training steps", "mean F1, blanked steps",
                      "F1 at the last blanked step", "beats model-free at every horizon > 1"], rows)

    return block(load("static_intersection", preset), path, body, INTERSECTION_NOTE)


def static_intersection() -> str:
    return _intersection("quick")


def static_intersection_converged() -> str:
    return _intersection("converged")


def static_intersection_long() -> str:
    return _intersection("long")


SEMANTIC_ROWS = {"GRU3DilConvBias_48": "GRU3DilConvBias_48",
                 "GRU3DilConv_48": "GRU3DilConv_48",
                 "GRU3DilConvBias_16": "GRU3DilConvBias_16",
                 "GRU3DilConvBias_48_no_pretraining": "GRU3DilConvBias_48, no pre-training",
                 "GRU3DilConvBias_48_no_pretraining_seed2": "the same, untrained tracker key 2",
                 "GRU3DilConvBias_48_no_pretraining_seed3": "the same, untrained tracker key 3",
                 "GRU3DilConvBias_48_end_to_end": "GRU3DilConvBias_48 trained end to end (beyond the thesis)"}
CLASSES = ["background", "pedestrian", "cyclist", "vehicle", "global"]


def _semantics(rows_wanted: list[str] | None) -> str:
    path = "results/semantics/quick/metrics.json"

    def body(m):
        iou = get(m, "tables", "iou") or {}
        rows = []
        for key in ordered(iou, list(SEMANTIC_ROWS)):
            if rows_wanted is not None and key not in rows_wanted:
                continue
            ref = THESIS_TABLE_4_1.get(key, {})
            rows.append([SEMANTIC_ROWS.get(key, key)] +
                        [f"{num(get(iou, key, c))} ({num(ref[c], 2)})" if c in ref else num(get(iou, key, c))
                         for c in CLASSES])
        return ("IoU per class, ours (thesis Table 4.1).\n\n" +
                table(["tracker"] + CLASSES, rows))

    return block(load("semantics"), path, body,
                 "Labels come from the simulated junction, a stand-in for the thesis's labelled Oxford "
                 "scans; each head is the thesis's 7x7 softmax read-out of the frozen tracker.")


def semantics() -> str:
    return _semantics([k for k in SEMANTIC_ROWS if k in THESIS_TABLE_4_1])


def semantics_all() -> str:
    return _semantics(None)


def semantics_binary() -> str:
    path = "results/semantics/quick/metrics.json"

    def body(m):
        t = m.get("tables", {})
        rows = [[k, num(get(t, "binary_dynamic_f1", k, "f1_dynamic")), num(v, 2)]
                for k, v in THESIS_BINARY_DYNAMIC_F1.items() if get(t, "binary_dynamic_f1", k) is not None]
        out = table(["tracker", "binary dynamic-object F1", "thesis (4.3.5)"], rows)
        gain = get(t, "pretraining_gain_global_iou")
        seeds = get(t, "no_pretraining_seeds")
        lines = []
        if isinstance(gain, dict):
            lines.append(f"- Global IoU gained by tracking pre-training (GRU3DilConvBias_48 minus no "
                         f"pre-training, key 1): {num(gain.get('GRU3DilConvBias_48_minus_no_pretraining'))}; "
                         f"against the mean over the untrained keys: "
                         f"{num(gain.get('GRU3DilConvBias_48_minus_no_pretraining_seed_mean'))} "
                         f"(thesis: {num(THESIS_TABLE_4_1['GRU3DilConvBias_48']['global'] - THESIS_TABLE_4_1['GRU3DilConvBias_48_no_pretraining']['global'], 2)}).")
        if isinstance(seeds, dict):
            lines.append(f"- No pre-training over untrained tracker keys {seeds.get('seeds')}: global IoU "
                         f"{pm(seeds.get('mean'), seeds.get('std'))} (mean ± sample std).")
        sem = get(t, "semantic_f1_5_5", "dataset2/GRU3_VO_semantic")
        if isinstance(sem, dict):
            lines.append(f"- Chapter 5.5 static/dynamic head on Dataset 2 (curve `dataset2/GRU3_VO_semantic`): "
                         f"mean F1 {num(sem.get('shown_mean_f1'))} on shown and "
                         f"{num(sem.get('blanked_mean_f1'))} on blanked steps.")
        return out + ("\n\n" + "\n".join(lines) if lines else "")

    return block(load("semantics"), path, body)


RECORDED_MODELS = ["GRU3_VO", "GRU3_no_VO", "last_observed", "last_observed_warped"]


def recorded() -> str:
    path = "results/recorded/quick/metrics.json"

    def body(m):
        t = m.get("tables", {})
        means = t.get("blanked_mean_f1", {})
        logs = list(means)
        models = ordered([k for log in logs for k in means[log]], RECORDED_MODELS)
        has_diff = any(get(t, "vo_minus", f"{log}/last_observed_warped") for log in logs)
        rows = []
        for log in logs:
            row = [log]
            for model in models:
                ci = get(t, "horizon_f1", f"{log}/{model}", "blanked_ci95")
                row.append(pm(get(means, log, model), ci))
            if has_diff:
                d = get(t, "vo_minus", f"{log}/last_observed_warped") or {}
                row.append(pm(d.get("blanked_mean"), d.get("blanked_ci95"), signed=True))
            rows.append(row)
        header = ["log"] + models + (["GRU3_VO - last_observed_warped"] if has_diff else [])
        return "Mean F1 over the blanked steps, ± a 95% interval over the test windows.\n\n" + table(header, rows)

    return block(load("recorded"), path, body,
                 "Real SICK logs (Radish: Intel Research Lab, Freiburg campus), beyond the thesis, which "
                 "has no numbers for them; its real moving-sensor data is the Oxford drive.")


def recorded_horizon() -> str:
    path = "results/recorded/quick/metrics.json"

    def body(m):
        hf = get(m, "tables", "horizon_f1") or {}
        horizons = sorted({int(k[1:].split("_")[0]) for r in hf.values() for k in r if re.fullmatch(r"h\d+_mean", k)})
        rows = [[key.replace("/", " / ")] + [pm(r.get(f"h{h}_mean"), r.get(f"h{h}_ci95")) for h in horizons]
                for key, r in hf.items()]
        return ("Mean F1 per blanked step (steps after the input stops), ± a 95% interval.\n\n" +
                table(["log / model"] + [f"h{h}" for h in horizons], rows))

    return block(load("recorded"), path, body)


def recorded_vs_warped() -> str:
    path = "results/recorded/quick/metrics.json"

    def body(m):
        vm = get(m, "tables", "vo_minus") or {}
        rows_of = {k.split("/")[0]: r for k, r in vm.items() if k.endswith("/last_observed_warped")}
        horizons = sorted({int(k[1:].split("_")[0]) for r in rows_of.values() for k in r
                           if re.fullmatch(r"h\d+_mean", k)})
        rows = [[log] + [pm(r.get(f"h{h}_mean"), r.get(f"h{h}_ci95"), signed=True) for h in horizons]
                + [pm(r.get("blanked_mean"), r.get("blanked_ci95"), signed=True)]
                for log, r in rows_of.items()]
        return ("GRU3_VO minus `last_observed_warped` (the odometry-warped memory), F1 at every "
                "blanked step, ± a 95% interval of the paired difference over test windows.\n\n" +
                table(["log"] + [f"h{h}" for h in horizons] + ["all blanked"], rows))

    return block(load("recorded"), path, body)


DRIVE_MODELS = {"vo": "VO", "no_vo": "no_VO", "last_observed_warped": "last_observed_warped",
                "last_observed": "last_observed"}


def drive() -> str:
    path = "results/drive/quick/metrics.json"

    def body(m):
        t = m.get("tables", {})
        mean, std = get(t, "blanked_mean_f1", "drive") or {}, get(t, "blanked_f1_std", "drive") or {}
        models = ordered(list(mean) + list(std), list(DRIVE_MODELS))
        rows = [["mean F1"] + [num(mean.get(k)) for k in models] + [THESIS_FIG_5_17["mean"]],
                ["std of F1"] + [num(std.get(k)) for k in models] + [THESIS_FIG_5_17["std"]]]
        return ("F1 over the blanked steps.\n\n" +
                table(["blanked steps"] + [DRIVE_MODELS.get(k, k) for k in models] + ["thesis"], rows))

    return block(load("drive"), path, body,
                 "A simulated drive (SUMO traffic, ideal planar lidar) on the real Helsinki OpenStreetMap "
                 "extract stands in for the thesis's Oxford drive.")


def chapter5() -> str:
    """One row per data set of chapter 5 (simulated, recorded, driven), each with its command:
    mean F1 over the blanked steps of the warped and unwarped trackers and the warped memory."""
    sources = {"moving_sensor": load("moving_sensor"), "recorded": load("recorded"),
               "drive": load("drive")}
    if all(m is None for m in sources.values()):
        return "No results yet: `results/{moving_sensor,recorded,drive}/quick/metrics.json` missing."
    rows = []
    ms, rec, drv = sources["moving_sensor"], sources["recorded"], sources["drive"]
    for ds, label in (("dataset1", "Dataset 1, static objects (simulated)"),
                      ("dataset2", "Dataset 2, static and dynamic (simulated)")):
        means = get(ms or {}, "tables", "blanked_mean_f1", ds)
        if means:
            vo, no_vo = (THESIS_FIG_5_12_5_15[ds][k].split(" (") for k in ("GRU3_VO", "GRU3_no_VO"))
            rows.append([label] + [num(means.get(k)) for k in
                                   ("GRU3_VO", "GRU3_no_VO", "last_observed_warped")]
                        + [f"VO {vo[0]}, no VO {no_vo[0]} ({vo[1]}", f"`{command_of(ms)}`"])
    for log, means in (get(rec or {}, "tables", "blanked_mean_f1") or {}).items():
        rows.append([f"{log} log (real SICK laser, beyond the thesis)"]
                    + [num(means.get(k)) for k in ("GRU3_VO", "GRU3_no_VO", "last_observed_warped")]
                    + ["-", f"`{command_of(rec)}`"])
    means = get(drv or {}, "tables", "blanked_mean_f1", "drive")
    if means:
        rows.append(["city drive (SUMO on the Helsinki OpenStreetMap map)"]
                    + [num(means.get(k)) for k in ("vo", "no_vo", "last_observed_warped")]
                    + [THESIS_FIG_5_17["mean"], f"`{command_of(drv)}`"])
    return ("Mean F1 over the blanked steps (inputs withheld), from each row's "
            "`results/<experiment>/quick/metrics.json`. Simulated and driven data stand in for the "
            "thesis's own; detail and spreads in docs/chapter5.md.\n\n"
            + table(["data", "warped (VO)", "unwarped (no VO)", "last_observed_warped", "thesis",
                     "command"], rows))


def _drive_binned(name: str, unit: str) -> str:
    path = "results/drive/quick/metrics.json"

    def body(m):
        bins = get(m, "tables", name) or {}
        keys = sorted(bins, key=lambda k: float(k))
        models = ordered([k for b in bins.values() for k in b if k != "frames"], list(DRIVE_MODELS))
        rows = [[f">= {k} {unit}", str(bins[k].get("frames", "-"))] + [num(bins[k].get(mm)) for mm in models]
                for k in keys]
        return table(["bin", "blanked frames"] + [DRIVE_MODELS.get(k, k) for k in models], rows)

    return block(load("drive"), path, body)


def drive_speed() -> str:
    return _drive_binned("f1_by_speed", "m/s")


def drive_yaw_rate() -> str:
    return _drive_binned("f1_by_yaw_rate", "deg/s")


ROAD_MODELS = ["Baseline", "StaticBiases", "DynamicBiases", "DynamicKernels"]
ROAD_COLUMNS = {"roadlayouts_test": "RoadLayouts, unseen test layouts",
                "roadlayouts_train": "RoadLayouts, training layouts",
                "osm_test": "OSM, unseen test segments",
                "osm_train": "OSM, training segments"}


def road_layout() -> str:
    path = "results/road_layout/quick/metrics.json"
    m = load("road_layout")
    if m is None:
        return f"No results yet: `{path}` is missing."
    means = get(m, "tables", "blanked_mean_f1") or {}
    cols = ordered(means, list(ROAD_COLUMNS))
    models = ordered([k for c in cols for k in means[c]], ROAD_MODELS)
    rows = [[model] + [num(get(means, c, model)) for c in cols] + [THESIS_CHAPTER_6.get(model, "-")]
            for model in models]
    commands = m.get("commands") or {}
    if commands:
        head = "Commands: " + ", ".join(f"`{c}`" for c in commands.values()) + f" (write `{path}`)."
    else:
        head = command_line(m, path)
    notes = []
    if any(c.startswith("roadlayouts") for c in cols):
        notes.append("RoadLayouts are simulated, as in the thesis.")
    if any(c.startswith("osm") for c in cols):
        notes.append("OSM uses the real Helsinki OpenStreetMap extract in place of the thesis's Oxford map.")
    return "\n".join([" ".join([head, "Mean F1 over the blanked steps.", *notes]), "",
                      table(["model"] + [ROAD_COLUMNS.get(c, c) for c in cols] + ["thesis (6.4)"], rows)])


LOCALISATION_ROWS = {"scenario_I": "Scenario I (train/test repeats of A)",
                     "scenario_II": "Scenario II (train A, test B)",
                     "scenario_III": "Scenario III (train B, test A)"}


def _localisation(preset: str) -> str:
    path = f"results/localisation/{preset}/metrics.json"

    def body(m):
        f1 = get(m, "tables", "f1") or {}
        rows = []
        for key in ordered(f1, list(LOCALISATION_ROWS)):
            ref = THESIS_TABLE_3_1.get(key, {})
            rows.append([LOCALISATION_ROWS.get(key, key), num(get(f1, key, "bow")), num(get(f1, key, "dap")),
                         num(get(f1, key, "no_appearance")), num(ref.get("bow")), num(ref.get("dap"))])
        return ("F1 at 25 matched landmarks.\n\n" +
                table(["scenario", "BoW", "DAP", "no appearance (d, c)", "thesis BoW", "thesis DAP"], rows))

    return block(load("localisation", preset), path, body,
                 "Rendered routes through a simulated park, with a real ORB + RANSAC localiser, stand in "
                 "for the thesis's Oxford park data.")


def localisation() -> str:
    return _localisation("quick")


def localisation_seed1() -> str:
    return _localisation("quick_seed1")


def benchmark_tracking() -> str:
    path = "results/benchmark_tracking/quick/metrics.json"

    def body(m):
        t = m.get("tables", {})
        rows = []
        for name in [k for k in t if k.startswith("GRU3_VO_")]:
            r = t[name]
            size = f"{r.get('features', '?')} maps, {r.get('kernel', '?')}x{r.get('kernel', '?')}"
            scan_lax = r.get("train_step_s/scan_lax_conv")
            rows.append([size, seconds(r.get("train_step_s/scan_custom_conv")),
                         seconds(r.get("train_step_s/unrolled_lax_conv")),
                         num(r.get("ratio_to_unrolled_lax/scan_custom_conv"), 2) + "x",
                         seconds(scan_lax) if scan_lax is not None else "not timed",
                         num(r.get("ratio_to_unrolled_lax/scan_lax_conv"), 1) + "x" if scan_lax is not None else "-",
                         num(r.get("filter_step_ms"), 1) + " ms", num(r.get("predict_10_steps_ms"), 0) + " ms"])
        out = table(["GRU3_VO (45 x 45, batch 4, 20 frames)", "train step: scan + dtrack.conv (shipped)",
                     "unrolled + JAX conv grads (reference)", "ratio", "scan + JAX conv grads", "ratio",
                     "forward step, batch 1", "10-step prediction"], rows)
        head = get(t, "semantic_head")
        if isinstance(head, dict):
            out += "\n\n" + table(
                [f"semantic head ({head.get('kernel')}x{head.get('kernel')} softmax on {head.get('features')} maps, "
                 f"{head.get('grid')} x {head.get('grid')}, batch {head.get('batch_size')}, {head.get('seq_len')} frames)",
                 "JAX conv grads (shipped)", "dtrack.conv", "ratio"],
                [["one training step, frozen tracker", seconds(head.get("train_step_s/lax_conv")),
                  seconds(head.get("train_step_s/custom_conv")), num(head.get("ratio_to_lax_conv/custom_conv"), 1) + "x"]])
        sim = get(t, "simulator", "sequences_per_s")
        extra = [f"Device `{m.get('device', '?')}`, {m.get('cpu_count', '?')} cores."]
        if sim is not None:
            extra.append(f"Simulator: {sim:.0f} sequences/s (Dataset 2).")
        extra.append(f"Thesis (4.2.4, GTX Titan, 100 x 100): {THESIS_FILTER_STEP_MS:.0f} ms per filter step, "
                     f"{THESIS_PREDICT_3S_MS:.0f} ms for a 3 s prediction.")
        return out + "\n\n" + " ".join(extra)

    return block(load("benchmark_tracking"), path, body)


def benchmark_vs_pytorch() -> str:
    path = "results/benchmark_tracking/quick/metrics.json"

    def body(m):
        t = m.get("tables", {})
        vs, floor = t.get("vs_pytorch") or {}, t.get("flop_floor") or {}
        if "skipped" in vs:
            return f"PyTorch comparison skipped: {vs['skipped']}"
        rows = [[name, seconds(r.get("dtrack_s")), seconds(r.get("torch_s")),
                 seconds(r.get("compiled_s")), num(r.get("speedup"), 2) + "x",
                 num(r.get("speedup_vs_compiled"), 2) + "x",
                 num(get(floor, name, "fraction"), 2), seconds(r.get("dtrack_glibc_default_s")),
                 num(r.get("keep_freed_memory_speedup"), 2) + "x"]
                for name, r in vs.items() if isinstance(r, dict)]
        out = table(["row (20 frames, one thread)", "dtrack, XLA's kernels (`DTRACK_NATIVE_CONV=0`)",
                     "PyTorch eager", "torch.compile",
                     "speedup vs eager", "speedup vs compiled", "fraction of the FLOP floor",
                     "dtrack, glibc's default", "gain from kept memory"], rows)
        for variant, intro, columns in (
                ("native", "With the native kernels (`DTRACK_NATIVE_CONV=1`) and the fused "
                 "cell off (`DTRACK_FUSED_CELL=0`), in the same run:",
                 ["dtrack, native kernels", "gain over XLA's kernels"]),
                ("fused", "With the native kernels and the fused cell (dtrack's default where "
                 "the kernels build; [below](#the-fused-cell)), in the same run:",
                 ["dtrack, fused cell", "gain over the native kernels"])):
            rows = [[name, seconds(r.get(f"dtrack_{variant}_s")),
                     num(r.get(f"{variant}_gain"), 2) + "x",
                     num(r.get(f"{variant}_speedup"), 2) + "x",
                     num(r.get(f"{variant}_speedup_vs_compiled"), 2) + "x",
                     num(get(floor, name, f"{variant}_fraction"), 2),
                     "-" if r.get(f"{variant}_loss_rel_diff") is None
                     else f"{r[f'{variant}_loss_rel_diff']:.0e}"]
                    for name, r in vs.items() if isinstance(r, dict) and f"dtrack_{variant}_s" in r]
            if rows:
                out += "\n\n" + intro + "\n\n" + table(
                    ["row", *columns, "speedup vs eager", "speedup vs compiled",
                     "fraction of the FLOP floor", "loss, relative difference"], rows)
        return out

    return block(load("benchmark_tracking"), path, body,
                 "One training step (forward, backward, Adam) of the same network: gru3vo_45 is "
                 "GRU3_VO (8 maps, 5x5) on 45 x 45 with the warp, dilbias16_100 "
                 "GRU3DilConvBias_16 on 100 x 100; b1 / b4 the batch size.")


def benchmark_breakdown() -> str:
    path = "results/benchmark_tracking/quick/metrics.json"

    def body(m):
        rows = [[name, seconds(_ms(r, "wall_ms")), seconds(_ms(r, "forward_conv_ms")),
                 seconds(_ms(r, "input_grad_conv_ms")), seconds(_ms(r, "weight_grad_conv_ms")),
                 seconds(_ms(r, "other_ms")), seconds(_ms(r, "dispatch_ms")),
                 num(r.get("conv_fraction"), 2)]
                for name, r in (get(m, "tables", "time_breakdown") or {}).items()
                if isinstance(r, dict)]
        return table(["row (one thread)", "traced step", "forward convolutions",
                      "input-gradient convolutions", "weight-gradient convolutions", "other work",
                      "between operations", "convolution share"], rows)

    return block(load("benchmark_tracking"), path, body,
                 "Where dtrack's training step of each row spends its time: a jax.profiler trace "
                 "of three steps, operations summed by kind (table `time_breakdown`).")


def _ms(row: dict, key: str):
    v = row.get(key)
    return v / 1000.0 if isinstance(v, (int, float)) else None


def benchmark_memory() -> str:
    path = "results/benchmark_tracking/quick/metrics.json"

    def body(m):
        rows = []
        for name, r in (get(m, "tables", "paper_memory") or {}).items():
            grid = " x ".join(str(g) for g in r.get("grid", []))
            rows.append([f"{name} ({r.get('model')}, {grid}, batch {r.get('batch_size')}, "
                         f"{r.get('seq_len')} frames)",
                         f"{num(r.get('xla_temp_mb'), 0)} MB", f"{num(r.get('peak_rss_mb'), 0)} MB",
                         seconds(r.get("step_s")),
                         f"{num(r.get('remat_xla_temp_mb'), 0)} MB",
                         f"{num(r.get('remat_peak_rss_mb'), 0)} MB",
                         seconds(r.get("remat_step_s"))])
        return table(["paper preset, largest model", "XLA temp", "peak RSS", "training step",
                      "with --remat: XLA temp", "peak RSS", "training step"], rows)

    return block(load("benchmark_tracking"), path, body,
                 "Two Adam steps at full shape on CPU, each setting in a fresh process: XLA's "
                 "compiled temporary buffers, the process's peak RSS and the second step's time.")


def benchmark_gp() -> str:
    path = "results/benchmark_gp/quick/metrics.json"

    def body(m):
        fs = get(m, "tables", "fit_speed") or {}
        rows = []
        for key in sorted(fs, key=lambda k: int(k.lstrip("N"))):
            r = fs[key]
            sk = r.get("sklearn_s")
            rows.append([key.lstrip("N"), f"{seconds(r.get('gpenv_s'))} ({seconds(r.get('gpenv_cold_s'))})",
                         seconds(sk) if sk is not None else "not run",
                         f"{num(r.get('speedup'), 1)}x ({num(r.get('speedup_cold'), 1)}x)" if sk is not None else "-",
                         f"{r['nll_gap']:.0e}" if isinstance(r.get("nll_gap"), (int, float)) else "-"])
        out = table(["N", "gpenv fit, warm (cold)", "scikit-learn fit", "speedup, warm (cold)",
                     "NLL gap (nats)"], rows)
        cs = get(m, "tables", "cold_start") or {}
        if cs:
            rows = [[k.lstrip("n"), seconds(r.get("cold_s")), seconds(r.get("second_process_s")),
                     seconds(r.get("warm_s")), seconds(r.get("sklearn_s")),
                     f"{num(r.get('speedup_second_process'), 1)}x"] for k, r in cs.items()]
            out += ("\n\nFresh processes sharing the persistent compilation cache the CLIs enable "
                    "(table `cold_start`):\n\n" + table(
                        ["N", "first process (empty cache)", "second process", "warm",
                         "scikit-learn", "speedup, second process"], rows))
        return out

    return block(load("benchmark_gp"), path, body,
                 "The same 5-parameter Matérn 3/2 model on both sides; cold times include JAX compilation.")


def performance_summary() -> str:
    """The README's performance lines: dtrack's training step against PyTorch (one thread, batch 1
    and 4) and gpenv's fit against scikit-learn in a second fresh process."""
    bt, gp = load("benchmark_tracking"), load("benchmark_gp")
    if bt is None and gp is None:
        return "No results yet: `results/benchmark_tracking/quick/metrics.json` is missing."
    vs = get(bt, "tables", "vs_pytorch") or {}
    rows = []
    for label, key in (("GRU3_VO training step, 45 x 45 (chapter 5)", "gru3vo_45"),
                       ("GRU3DilConvBias_16 training step, 100 x 100 (chapter 4)", "dilbias16_100")):
        r1, r4 = vs.get(key + "_b1") or {}, vs.get(key + "_b4") or {}

        def cells(prefix: str) -> list[str]:  # "" (XLA's kernels), "native_" or "fused_"
            step = f"dtrack_{prefix}s"
            return [f"{seconds(r1.get(step))} / {seconds(r4.get(step))}",
                    f"{num(r1.get(prefix + 'speedup'), 2)}x / {num(r4.get(prefix + 'speedup'), 2)}x",
                    f"{num(r1.get(prefix + 'speedup_vs_compiled'), 2)}x / "
                    f"{num(r4.get(prefix + 'speedup_vs_compiled'), 2)}x"]

        xla = cells("")
        if "dtrack_native_s" in r1:  # the default where the kernels build first, XLA's last
            if "dtrack_fused_s" in r1:
                rows.append([label, *cells("fused_")])
                rows.append(["same, fused cell off (`DTRACK_FUSED_CELL=0`)", *cells("native_")])
            else:
                rows.append([label, *cells("native_")])
            rows.append(["same, XLA's kernels (`DTRACK_NATIVE_CONV=0`)", *xla])
        else:
            rows.append([label, *xla])
    cs = get(gp, "tables", "cold_start", "n1000") or {}
    rows.append(["gpenv GP fit, N = 1000, second fresh process", seconds(cs.get("second_process_s")),
                 f"{num(cs.get('speedup_second_process'), 1)}x", "-"])
    head = ("Commands: `python -m experiments.benchmark_tracking`, `python -m experiments.benchmark_gp` "
            "(one CPU thread; speedup = reference time / ours, measured in the same run).")
    return "\n".join([head, "", table(["workload", "ours, batch 1 / 4", "vs PyTorch eager (scikit-learn)",
                                         "vs torch.compile"], rows)])


def planning() -> str:
    path = "results/planning/quick/metrics.json"

    def body(m):
        cr = get(m, "tables", "crossing") or {}
        rows = []
        for name, r in cr.items():
            ci = r.get("collision_ci95") or [None, None]
            rows.append([name, f"{num(r.get('collision_rate'), 3)} [{num(ci[0], 2)}, {num(ci[1], 2)}]",
                         num(r.get("success_rate"), 3), num(r.get("time_to_goal"), 1),
                         num(r.get("path_length"), 1), str(r.get("episodes", "-"))])
        out = ("Crossing: the robot plans with space-time A* on each predictor's cost volume.\n\n"
               + table(["predictor", "collision rate [95%]", "success rate", "time to goal (steps)",
                        "path length (cells)", "episodes"], rows))
        env = get(m, "tables", "envelope") or {}
        if env:
            out += "\n\nEnvelope-aware paths in the rendered park (real ORB/PnP localiser on rendered views):\n\n"
            out += table(["path", "predicted failure fraction", "actual failure fraction",
                          "length (m)"],
                         [[k, num(r.get("predicted_failure_frac")), num(r.get("actual_failure_frac")),
                           num(r.get("path_length"), 1)] for k, r in env.items()])
        cal = get(m, "tables", "calibration") or {}
        if cal:
            out += "\n\nCalibration on visible cells of held-out blanked steps (before / after temperature scaling):\n\n"
            out += table(["model", "ECE", "ECE, occupied or predicted", "NLL", "blanked F1",
                          "filter step"],
                         [[k, f"{num(r.get('ece'), 4)} / {num(r.get('ece_ts'), 4)}",
                           f"{num(r.get('ece_occupied'))} / {num(r.get('ece_occupied_ts'))}",
                           f"{num(r.get('nll'), 4)} / {num(r.get('nll_ts'), 4)}",
                           num(r.get("f1_blanked")),
                           f"{num(r.get('step_ms'), 1)} ms"] for k, r in cal.items()])
        return out

    return block(load("planning"), path, body,
                 "Beyond the thesis (its chapter 7 future work); the crossing world is simulated and "
                 "the park is rendered, stand-ins for real traffic and a real park.")


def planning_summary() -> str:
    path = "results/planning/quick/metrics.json"

    def body(m):
        t = get(m, "tables") or {}
        cr, env, cal = t.get("crossing", {}), t.get("envelope", {}), t.get("calibration", {})
        g = lambda d, r, c, k=3: num(get(d, r, c), k)
        rows = [["crossing: collision rate (success rate)",
                 f"current scan {g(cr, 'current_scan', 'collision_rate')} "
                 f"({g(cr, 'current_scan', 'success_rate')})",
                 f"deep tracker {g(cr, 'deep_tracker', 'collision_rate')} "
                 f"({g(cr, 'deep_tracker', 'success_rate')})",
                 f"oracle {g(cr, 'oracle', 'collision_rate')} ({g(cr, 'oracle', 'success_rate')})"],
                ["park: path fraction where the real localiser fails",
                 f"shortest {g(env, 'shortest', 'actual_failure_frac')}",
                 f"envelope-aware {g(env, 'envelope_aware', 'actual_failure_frac')}", "-"],
                ["calibration: ECE on visible cells",
                 f"one tracker {g(cal, 'single', 'ece', 4)}",
                 f"4-tracker ensemble {g(cal, 'ensemble', 'ece', 4)}", "-"]]
        return table(["study", "reference", "with predictions", "bound"], rows)

    return block(load("planning"), path, body,
                 "Beyond the thesis (its chapter 7 future work), in a simulated crossing world and "
                 "the rendered park.")


def benchmark_dynconv() -> str:
    path = "results/benchmark_dynconv/quick/metrics.json"

    def body(m):
        t = m.get("tables", {})
        rows = []
        for name, r in t.items():
            rows.append([name] + [f"{num(r.get(f'{k}/dynamic_conv'), 1)} ms "
                                  f"({num(r.get(f'ratio_to_ordinary/{k}/dynamic_conv'), 2)}x)"
                                  for k in ("fwd_ms", "fwd_bwd_ms", "scan_fwd_bwd_ms")])
        return ("Per-pixel (dynamic) convolution, and in brackets its ratio to an ordinary convolution "
                "of the same size.\n\n" + table(["setting", "forward", "forward + backward",
                                                 "inside lax.scan, forward + backward"], rows))

    return block(load("benchmark_dynconv"), path, body)


TABLES: dict[str, Callable[[], str]] = {
    "chapter5": chapter5,
    "moving_sensor": moving_sensor,
    "recorded": recorded,
    "recorded_horizon": recorded_horizon,
    "recorded_vs_warped": recorded_vs_warped,
    "drive": drive,
    "drive_speed": drive_speed,
    "drive_yaw_rate": drive_yaw_rate,
    "static_intersection": static_intersection,
    "static_intersection_converged": static_intersection_converged,
    "static_intersection_long": static_intersection_long,
    "semantics": semantics,
    "semantics_all": semantics_all,
    "semantics_binary": semantics_binary,
    "road_layout": road_layout,
    "localisation": localisation,
    "localisation_seed1": localisation_seed1,
    "planning": planning,
    "planning_summary": planning_summary,
    "benchmark_tracking": benchmark_tracking,
    "benchmark_vs_pytorch": benchmark_vs_pytorch,
    "benchmark_breakdown": benchmark_breakdown,
    "benchmark_memory": benchmark_memory,
    "benchmark_gp": benchmark_gp,
    "performance_summary": performance_summary,
    "benchmark_dynconv": benchmark_dynconv,
}

# ----------------------------------------------------------------------------------------------
# Markers

MARKER = re.compile(r"(<!-- report:([A-Za-z0-9_]+) -->\n)(.*?)(<!-- /report:\2 -->)", re.S)


def documents(root: pathlib.Path = ROOT) -> list[pathlib.Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def render(text: str, cache: dict[str, str]) -> tuple[str, list[str]]:
    """`text` with every marked table regenerated, and the names of the tables that changed."""
    stale: list[str] = []

    def sub(match: re.Match) -> str:
        name = match.group(2)
        if name not in TABLES:
            raise SystemExit(f"unknown report table {name!r}; known: {', '.join(TABLES)}")
        if name not in cache:
            cache[name] = TABLES[name]().rstrip("\n")
        new = cache[name] + "\n\n"  # a blank line ends the table before the closing marker
        if match.group(3) != new:
            stale.append(name)
        return match.group(1) + new + match.group(4)

    return MARKER.sub(sub, text), stale


def check(root: pathlib.Path = ROOT) -> list[str]:
    """'file: table' for every stale table in README.md and docs/*.md (empty when all are current)."""
    cache: dict[str, str] = {}
    out = []
    for path in documents(root):
        if path.is_file():
            _, stale = render(path.read_text(), cache)
            out += [f"{path.relative_to(root)}: {name}" for name in stale]
    return out


def write(root: pathlib.Path = ROOT) -> list[str]:
    cache: dict[str, str] = {}
    changed = []
    for path in documents(root):
        if not path.is_file():
            continue
        text = path.read_text()
        new, stale = render(text, cache)
        if new != text:
            path.write_text(new)
            changed += [f"{path.relative_to(root)}: {name}" for name in stale]
    return changed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__.split("\n\n")[0])
    p.add_argument("--write", action="store_true", help="rewrite the marked tables in README.md and docs/*.md")
    p.add_argument("--check", action="store_true", help="exit 1 naming each marked table that is stale")
    p.add_argument("--table", nargs="*", default=None, help="print only these tables")
    args = p.parse_args(argv)
    if args.write:
        for line in write():
            print(f"updated {line}")
    if args.check:
        stale = check()
        for line in stale:
            print(f"stale table {line}: run python -m experiments.report --write", file=sys.stderr)
        return 1 if stale else 0
    if not args.write:
        for name in args.table or TABLES:
            if name not in TABLES:
                p.error(f"unknown table {name!r}; known: {', '.join(TABLES)}")
            print(f"<!-- report:{name} -->\n{TABLES[name]()}\n<!-- /report:{name} -->\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
