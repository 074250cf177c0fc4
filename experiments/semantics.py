"""Scene semantics by inductive transfer (thesis 4.3 and 5.5): small decoders on the hidden state
of frozen trackers pre-trained for tracking, trained on a small labelled subset. Reproduces Table
4.1 (per-class and global IoU of a 7x7 softmax head on GRU3DilConvBias_48, GRU3DilConv_48,
GRU3DilConvBias_16, and on the untrained GRU3DilConvBias_48: no pre-training), the binary
static/dynamic F1 of 4.3.5, Figs 4.12 and 4.14, and Fig 5.27 (two-layer static/dynamic decoder on
the moving-sensor Dataset 2 GRU3_VO); beyond the thesis, GRU3DilConvBias_48 trained end to end on
the labels (`--no-end-to-end` skips it).

    python -m experiments.semantics             # 'quick' (about 48 min on 2 CPU cores)
    python -m experiments.semantics smoke       # seconds; used by the tests

The trackers are the bundles that `experiments.static_intersection` (preset `--trackers`) and
`experiments.moving_sensor` (`--ms-preset`) write; where one is missing, that experiment's command
trains it first (`--train-only`, a subprocess). Sequences are rebuilt from the data spec each
bundle records (`sims.datasets`). Labels: the junction's per-cell classes on observed occupied
cells (docs/chapter4.md). Writes results/semantics/<preset>/metrics.json and figures beside it.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import time
from dataclasses import dataclass
from typing import ClassVar

import jax
import numpy as np

from dtrack import bundle, metrics, semantic
from dtrack import filter as dt
from dtrack.bundle import config_to_json
from dtrack.train import padded_chunks, sequence_batch
from experiments import figures, results, tracking
from sims import datasets

EXPERIMENT = "semantics"
PRETRAINED = ("GRU3DilConvBias_48", "GRU3DilConv_48", "GRU3DilConvBias_16")
SCRATCH = "GRU3DilConvBias_48"  # model of the no-pre-training and end-to-end rows
NO_PRETRAINING = f"{SCRATCH}_no_pretraining"  # Table 4.1d: head on the frozen random tracker
END_TO_END = f"{SCRATCH}_end_to_end"  # beyond the thesis: the whole network trained on labels
BINARY = ("GRU3DilConvBias_48", "GRU3DilConv_48")  # thesis 4.3.5
MS_TRACKER = "dataset2_GRU3_VO"  # 5.5: the moving-sensor Dataset 2 tracker's bundle
CLASS_COLOURS = ["#7f7f7f", "#2ca02c", "#ff7f0e", "#1f77b4"]  # background, ped., cyc., vehicle


@dataclass(frozen=True)
class Config(tracking.OptimiserFields):
    """The optimiser fields train every head (the no-pre-training network too); `ms_steps` and
    `ms_batch_size` replace two of them for the 5.5 decoder. Trackers are the bundles their own
    experiments write under `ckpt_root` (`tracking.bundle_dir`)."""

    preset: str = "quick"
    """Name of the preset; results go to <out>/semantics/<preset>/."""
    trackers: str = "transfer"
    """experiments.static_intersection preset whose trained trackers' bundles are read (that
    command trains them first where a bundle is missing); `transfer` trains the three Table 4.1
    models up to quick's 600 GRU steps with converged's patience, since the thesis pre-trains
    them to convergence."""
    ms_preset: str = "quick"
    """experiments.moving_sensor preset whose Dataset 2 GRU3_VO bundle is read (5.5; trained
    first where missing)."""
    n_label_train: int = 50
    """Labelled training sequences, from the tracker's training split (scans = x seq_len)."""
    n_label_val: int = 16
    """Labelled validation sequences (early stopping), from the tracker's validation split."""
    label_recording: bool = True
    """Labelled training and validation scans are one continuous recording each (consecutive
    sequences of one scene, as a hand-labelled stretch of a real log: thesis 4.3.4, "the 3 minute
    long labelled dataset"); --no-label-recording takes the first independent sequences of the
    tracker's splits instead. Test scans are always independent test sequences."""
    n_label_test: int = 20
    """Labelled test sequences, from the tracker's test split."""
    untrained_seeds: tuple[int, ...] = (1, 2, 3)
    """Keys of the randomly initialised trackers read by no-pre-training heads, one head each.
    The first gives the Table 4.1d row `GRU3DilConvBias_48_no_pretraining`, the others rows
    `..._no_pretraining_seed<k>`; table `no_pretraining_seeds` has their global IoU, mean and
    std, and the pre-training gain is also given against that mean, because which random tracker
    the head reads moves its score by a few hundredths."""
    end_to_end: bool = True
    """Also train the whole GRU3DilConvBias_48 from its random initialisation on the labels (the
    semantic errors back-propagated through the hidden state and time, which the thesis leaves to
    future work, 4.3.5); the row `GRU3DilConvBias_48_end_to_end`, not part of Table 4.1."""
    steps: int = 400
    """Maximum optimiser steps per head (the end-to-end network gets the same)."""
    batch_size: int = 2
    """Sequences per step."""
    optimizer: str = "adam"
    """'adagrad' (thesis), 'adam' or 'sgd'."""
    learning_rate: float = 3e-3
    """Learning rate (thesis: Adagrad 0.01)."""
    grad_clip: float | None = 1.0
    """Optional global-norm gradient clip."""
    eval_every: int = 50
    """Steps between validation passes."""
    patience: int = 4
    """Validation passes without improvement before early stopping."""
    ckpt_every: int = 50
    """Steps between orbax checkpoints of a head."""
    ms_n_train: int = 200
    """5.5: Dataset 2 training sequences for the decoder (from moving_sensor's training split)."""
    ms_n_val: int = 40
    """5.5: validation sequences (moving_sensor's validation split)."""
    ms_n_test: int = 100
    """5.5: test sequences (moving_sensor's test split)."""
    ms_steps: int = 400
    """5.5: maximum optimiser steps of the decoder."""
    ms_batch_size: int = 4
    """5.5: sequences per step."""

    def __post_init__(self):
        super().__post_init__()
        tracking.require_counts(self, ("n_label_train", "n_label_val", "n_label_test", "patience",
                                       "ms_n_train", "ms_n_val", "ms_n_test", "ms_steps",
                                       "ms_batch_size"))
        if not self.untrained_seeds or len(set(self.untrained_seeds)) != len(self.untrained_seeds):
            raise ValueError(f"--untrained-seeds must be one or more distinct integers, got "
                             f"{list(self.untrained_seeds)}")
        tracking.require_examples("--n-label-train", self.n_label_train, self.batch_size)
        tracking.require_examples("--ms-n-train", self.ms_n_train, self.ms_batch_size,
                                  "--ms-batch-size")
        for flag, name in (("--trackers", self.trackers), ("--ms-preset", self.ms_preset)):
            if not name or "/" in name:
                raise ValueError(f"{flag} must name a preset, got {name!r}")

    experiment: ClassVar[str] = EXPERIMENT


PRESETS = {
    # smoke: as many labelled training as validation sequences, so that both recordings have one
    # length and share one simulator compile.
    "smoke": ("Seconds: the smoke trackers, a few sequences and steps.",
              Config(preset="smoke", trackers="smoke", ms_preset="smoke", n_label_train=2,
                     untrained_seeds=(1, 2),
                     n_label_val=2, n_label_test=2, steps=3, eval_every=2, ckpt_every=2,
                     ms_n_train=4, ms_n_val=2, ms_n_test=3, ms_steps=3, ms_batch_size=2,
                     progress=False)),
    "quick": ("Default: the static_intersection `transfer` and moving_sensor `quick` trackers "
              "(trained first where their bundles are missing), 1000 / 400 labelled scans, "
              "Adam; --no-end-to-end --untrained-seeds 1 saves about 5 min.",
              Config(preset="quick")),
    "paper": ("Thesis scale: 1000 / 400 labelled scans of 40 frames, Adagrad 0.01, batch 1; 5.5 "
              "on 800 / 200 Dataset 2 sequences.",
              Config(preset="paper", trackers="paper", ms_preset="paper", n_label_train=25,
                     n_label_val=10, n_label_test=10, steps=100000, batch_size=1,
                     optimizer="adagrad", learning_rate=0.01, grad_clip=None, eval_every=1000,
                     ckpt_every=1000, patience=10, ms_n_train=800, ms_n_val=100, ms_n_test=200,
                     ms_steps=160000, ms_batch_size=1)),
}


# ----------------------------------------------------------------------------- data
def subset(data: dict, n: int) -> dict:
    return {k: v[:n] for k, v in data.items()}


def batches(splits: dict, shown: np.ndarray, cached: dict | None):
    """`make_batch(split, idx)` for `semantic.train_head`; `splits[s]` holds the tracking arrays
    plus `labels` (and `label_mask`); `cached[s]` = (logits, hidden) of a frozen tracker."""
    def make_batch(split, idx):
        d = splits[split]
        batch = {**sequence_batch(d, idx, shown), "labels": d["labels"][idx]}
        if "label_mask" in d:
            batch["label_mask"] = d["label_mask"][idx].astype(np.float32)
        if cached is not None:
            batch["occupancy_logits"] = cached[split][0][idx]
            batch["hidden"] = cached[split][1][idx].astype(np.float32)
        return batch
    return make_batch


def predict_all(tcfg, head, params, split: dict, shown, chunk: int = 4) -> dict[str, np.ndarray]:
    """`semantic.predict` over every sequence of `split`, as host arrays."""
    out: dict[str, list] = {}
    for idx, real in padded_chunks(len(split["ego"]), chunk):
        batch = batches({"test": split}, shown, None)("test", idx)
        for k, v in semantic.predict(tcfg, head, params, batch).items():
            out.setdefault(k, []).append(np.asarray(v)[:real])
    return {k: np.concatenate(v) for k, v in out.items()}


# ----------------------------------------------------------------------------- chapter 4.3
@functools.lru_cache(maxsize=4)
def junction_trackers(cfg: Config) -> dict[str, bundle.Bundle]:
    """The static_intersection bundles of PRETRAINED (trained first if missing), once per run;
    they must share one data spec and input schedule."""
    found = tracking.trained_bundles("static_intersection", cfg.trackers, PRETRAINED,
                                     ("--models", *PRETRAINED), ckpt_root=cfg.ckpt_root,
                                     out=cfg.out, progress=cfg.progress, flag="--trackers")
    first = found[PRETRAINED[0]].provenance
    for name, b in found.items():
        for key in ("data", "shown"):
            if b.provenance.get(key) != first.get(key):
                raise ValueError(f"bundles {PRETRAINED[0]} and {name} of static_intersection "
                                 f"{cfg.trackers} differ in provenance {key!r}; retrain them")
    return found


def _check_limits(spec: dict, limits: tuple[tuple[str, str, int], ...], source: str) -> None:
    """Labelled subsets must fit the splits the trackers' data spec holds."""
    for flag, split, n in limits:
        if n > spec["sizes"][split]:
            raise ValueError(f"{flag} must be <= {spec['sizes'][split]} (the {split} split of "
                             f"{source}), got {n}")


def junction(cfg: Config) -> tuple[dict, np.ndarray]:
    """`(data spec, input schedule (T,) bool)` of the junction trackers' training data."""
    prov = junction_trackers(cfg)[PRETRAINED[0]].provenance
    spec = prov["data"]
    limits = (("--n-label-test", "test", cfg.n_label_test),)
    if not cfg.label_recording:
        limits += (("--n-label-train", "train", cfg.n_label_train),
                   ("--n-label-val", "val", cfg.n_label_val))
    _check_limits(spec, limits, f"static_intersection {cfg.trackers}")
    return spec, np.asarray(prov["shown"], bool)


@functools.lru_cache(maxsize=2)
def junction_dataset(cfg: Config) -> dict[str, dict]:
    """The trackers' train / val / test sequences, rebuilt from their data spec."""
    return datasets.from_spec(junction(cfg)[0])


@functools.lru_cache(maxsize=4)
def labelled_recording(cfg: Config, split: str, n: int) -> dict[str, np.ndarray]:
    """`sims.datasets.recording_from_spec` of the trackers' data, once per run (Table 4.1 and
    the binary heads share it)."""
    return datasets.recording_from_spec(junction(cfg)[0], split, n)


def junction_splits(cfg: Config, binary: bool) -> dict[str, dict]:
    sizes = {"train": cfg.n_label_train, "val": cfg.n_label_val, "test": cfg.n_label_test}
    splits = {}
    for split, n in sizes.items():
        if cfg.label_recording and split != "test":
            d = labelled_recording(cfg, split, n)
        else:
            d = subset(junction_dataset(cfg)[split], n)
        labels, labelled = semantic.class_labels(d["classes"], d["occupancy"])
        if binary:
            labels = d["dynamic"].astype(np.int32)
        splits[split] = {**d, "labels": labels, "label_mask": labelled}
    return splits


def fit_head(cfg: Config, name: str, tcfg, tracker, head, splits, shown, *, weights=None,
             frozen: bool = True, steps: int | None = None, batch_size: int | None = None):
    """Train one head on the frozen `tracker` (pre-trained or random: errors reach only the
    head), or with `frozen=False` the head and the tracker together."""
    cached = ({s: semantic.frozen_outputs(tcfg, tracker, splits[s], shown)
               for s in ("train", "val")}
              if frozen else None)
    tc = cfg.optimiser_config(steps=steps, batch_size=batch_size)
    ckpt = (pathlib.Path(cfg.ckpt_root) / EXPERIMENT / cfg.preset / name).resolve()
    params, fit = semantic.train_head(
        jax.random.key(0), tcfg, head, tracker, batches(splits, shown, cached),
        len(splits["train"]["ego"]), len(splits["val"]["ego"]), tc, freeze_tracker=frozen,
        weights=weights, ckpt_dir=ckpt, progress=cfg.progress,
        fingerprint=head_fingerprint(tcfg, head, tracker, splits, shown, frozen, weights),
        desc=f"{name} ({'head' if frozen else 'end to end'}, {tcfg.name})")
    summary = {"best_step": fit.best_step, "best_val_loss": fit.best_val,
               "epochs_to_converge": fit.best_step * tc.batch_size / len(splits["train"]["ego"]),
               "steps_run": fit.steps_run, "stopped_early": fit.stopped_early,
               "train_wall_s": fit.wall_time}
    return params, summary


def head_fingerprint(tcfg, head, tracker, splits, shown, frozen, weights) -> dict:
    """What identifies a head's training run beyond its TrainConfig: the tracker (config and
    parameters), the head, the labelled data, the schedule, freezing and class weights."""
    fields = ("visibility", "occupancy", "ego", "labels", "label_mask")
    return {"model": config_to_json(tcfg), "head": dataclasses.asdict(head),
            "tracker": tracking.digest({jax.tree_util.keystr(p): np.asarray(x) for p, x in
                                        jax.tree_util.tree_flatten_with_path(tracker)[0]}),
            "data": tracking.digest({f"{s}/{k}": v for s in ("train", "val")
                                     for k, v in splits[s].items() if k in fields}),
            "shown": [bool(v) for v in np.asarray(shown)], "frozen": bool(frozen),
            "weights": None if weights is None else [float(w) for w in np.asarray(weights)]}


def table_rows(cfg: Config) -> list[tuple[str, str, bool, bool, int | None]]:
    """`(row, model, pre-trained, frozen, key of the untrained tracker)` of Table 4.1, with one
    no-pre-training row per `untrained_seeds` (plus the end-to-end row if asked).

    Table 4.1d, "no pre-training on tracking", is the same 7x7 head on GRU3DilConvBias_48 left at
    its random initialisation (keys `untrained_seeds`), trained like the others: the thesis
    back-propagates the classification errors "*only* ... through the classifier's decoder
    layer" (4.3.4, its emphasis) and names back-propagating them "through the hidden state and
    time" as future work (4.3.5). The end-to-end row is that future work, from the same
    initialisation as the first no-pre-training row."""
    first, *more = cfg.untrained_seeds
    rows = [(m, m, True, True, None) for m in PRETRAINED] + [
        (NO_PRETRAINING, SCRATCH, False, True, first)]
    rows += [(f"{NO_PRETRAINING}_seed{k}", SCRATCH, False, True, k) for k in more]
    return rows + ([(END_TO_END, SCRATCH, False, False, first)] if cfg.end_to_end else [])


def table_4_1(cfg: Config, shown) -> tuple[dict, dict, dict, dict]:
    """IoU rows, confusion matrices, test predictions and training summaries of Table 4.1."""
    splits = junction_splits(cfg, binary=False)
    weights = semantic.class_weights(splits["train"]["labels"], splits["train"]["label_mask"])
    head = semantic.multiclass_head()
    iou, confusion, preds, training = {}, {}, {}, {}
    for row, model, pretrained, frozen, seed in table_rows(cfg):
        found = junction_trackers(cfg)[model]
        tcfg, tracker = found.cfg, found.params
        if not pretrained:
            tracker = dt.init_params(jax.random.key(seed), tcfg)
        params, training[row] = fit_head(cfg, row, tcfg, tracker, head, splits, shown,
                                         weights=weights, frozen=frozen)
        test = splits["test"]
        preds[row] = predict_all(tcfg, head, params, test, shown)
        conf = semantic.confusion_matrix(preds[row]["labels"], test["labels"], preds[row]["mask"])
        confusion[row] = np.asarray(conf)
        iou[row] = semantic.iou_table(conf)
    training["class_weights"] = [float(w) for w in weights]
    return iou, confusion, preds, training


def binary_f1(cfg: Config, shown) -> tuple[dict, dict, dict]:
    """Thesis 4.3.5: static vs dynamic sigmoid head (no weights), mean per-frame F1 of DYNAMIC."""
    splits = junction_splits(cfg, binary=True)
    head = semantic.binary_head()
    scores, preds, training = {}, {}, {}
    for model in BINARY:
        found = junction_trackers(cfg)[model]
        tcfg, tracker = found.cfg, found.params
        params, training[model] = fit_head(cfg, f"{model}_binary", tcfg, tracker, head, splits,
                                           shown)
        preds[model] = predict_all(tcfg, head, params, splits["test"], shown)
        f1 = semantic.dynamic_scores(preds[model]["probs"], splits["test"]["labels"],
                                     preds[model]["mask"]).f1
        scores[model] = {"f1_dynamic": float(np.mean(f1))}
    return scores, {"test": splits["test"], **preds}, training


# ----------------------------------------------------------------------------- chapter 5.5
def moving_sensor_semantics(cfg: Config) -> tuple[np.ndarray, dict]:
    """Fig 5.27: the two-layer decoder on the frozen Dataset 2 GRU3_VO tracker; per-frame F1
    `(N, T)` of DYNAMIC on visible, predicted-occupied test cells."""
    found = tracking.trained_bundles("moving_sensor", cfg.ms_preset, (MS_TRACKER,),
                                     ("--datasets", "2", "--models", "GRU3_VO"),
                                     ckpt_root=cfg.ckpt_root, out=cfg.out,
                                     progress=cfg.progress, flag="--ms-preset")[MS_TRACKER]
    spec, shown = found.provenance["data"], np.asarray(found.provenance["shown"], bool)
    _check_limits(spec, (("--ms-n-train", "train", cfg.ms_n_train),
                         ("--ms-n-val", "val", cfg.ms_n_val),
                         ("--ms-n-test", "test", cfg.ms_n_test)), f"moving_sensor {cfg.ms_preset}")
    data, tcfg, tracker = datasets.from_spec(spec), found.cfg, found.params
    sizes = {"train": cfg.ms_n_train, "val": cfg.ms_n_val, "test": cfg.ms_n_test}
    splits = {s: {**subset(data[s], n), "labels": data[s]["dynamic"][:n].astype(np.int32)}
              for s, n in sizes.items()}
    head = semantic.decoder_head()
    params, summary = fit_head(cfg, "dataset2_GRU3_VO_decoder", tcfg, tracker, head, splits,
                               shown, steps=cfg.ms_steps, batch_size=cfg.ms_batch_size)
    pred = predict_all(tcfg, head, params, splits["test"], shown)
    f1 = semantic.dynamic_scores(pred["probs"], splits["test"]["labels"], pred["mask"]).f1
    return np.asarray(f1), {**summary, "shown": shown, "grid": (tcfg.grid_shape, tcfg.cell_size)}


# ----------------------------------------------------------------------------- main
def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    spec, shown = junction(cfg)
    iou, confusion, preds, training = table_4_1(cfg, shown)
    binary, binary_preds, training["binary"] = binary_f1(cfg, shown)
    f1, summary = moving_sensor_semantics(cfg)
    ms_shown = summary.pop("shown")
    (ms_h, ms_w), ms_cell = summary.pop("grid")
    training["dataset2/GRU3_VO_semantic"] = summary
    mean, std = metrics.f1_curve(f1)
    curves = {"dataset2/GRU3_VO_semantic": results.curve(mean, std, ~ms_shown)}
    best = max(iou[m]["global"] for m in PRETRAINED)
    gain = {"best_pretrained_minus_no_pretraining": best - iou[NO_PRETRAINING]["global"],
            f"{SCRATCH}_minus_no_pretraining":
                iou[SCRATCH]["global"] - iou[NO_PRETRAINING]["global"]}
    untrained = [iou[r]["global"] for r, _, pre, frozen, _ in table_rows(cfg)
                 if frozen and not pre]
    untrained_iou = {"seeds": list(cfg.untrained_seeds), "global_iou": untrained,
                     "mean": float(np.mean(untrained)),
                     "std": float(np.std(untrained, ddof=1)) if len(untrained) > 1 else 0.0}
    gain["best_pretrained_minus_no_pretraining_seed_mean"] = best - untrained_iou["mean"]
    gain[f"{SCRATCH}_minus_no_pretraining_seed_mean"] = (iou[SCRATCH]["global"]
                                                          - untrained_iou["mean"])
    if END_TO_END in iou:
        gain[f"{SCRATCH}_minus_end_to_end"] = iou[SCRATCH]["global"] - iou[END_TO_END]["global"]
    tables = {"iou": iou, "binary_dynamic_f1": binary,
              "confusion": {r: c.tolist() for r, c in confusion.items()},
              "pretraining_gain_global_iou": gain, "no_pretraining_seeds": untrained_iou,
              "semantic_f1_5_5": {"dataset2/GRU3_VO_semantic": {
                  "mean_f1": float(np.mean(f1)), "blanked_mean_f1": float(f1[:, ~ms_shown].mean()),
                  "shown_mean_f1": float(f1[:, ms_shown].mean())}}}
    _figures(cfg, out, confusion, preds, binary_preds, curves, shown)
    runtime = time.perf_counter() - t0
    size = spec["config"]["grid_size"]
    path = results.write_metrics(
        out, experiment=EXPERIMENT, preset=cfg.preset,
        seeds=[spec["seed"], 0, *cfg.untrained_seeds],
        runtime_s=runtime, curves=curves, tables=tables, config=cfg,
        extra={"training": training,
               "grid": f"junction {size} x {size} cells of {spec['config']['cell_size']} m; "
                       f"moving sensor {ms_h} x {ms_w} of {ms_cell:g} m",
               "labelled_scans": {"train": cfg.n_label_train * len(shown),
                                  "test": cfg.n_label_test * len(shown)},
               "iou_convention": "confusion pooled over every test frame (shown and blanked) on "
                                 "visible occupied labelled cells; global = pooled TP / "
                                 "(TP + FP + FN) over classes",
               "f1_convention": "per frame, DYNAMIC class; 4.3.5 on labelled returns, 5.5 on "
                                "visible cells predicted occupied; empty frames score 0"})
    print(json.dumps({k: tables[k] for k in ("iou", "binary_dynamic_f1", "semantic_f1_5_5")},
                     indent=1))
    print(f"metrics: {path}\nfigures: {sorted(str(p) for p in out.glob('*.png'))}")
    return json.loads(path.read_text())


def _figures(cfg, out, confusion, preds, binary_preds, curves, shown) -> None:
    _plot_confusions(out / "fig4_14_confusion.png",
                     {r: c for r, c in confusion.items() if "_seed" not in r})
    test = binary_preds["test"]
    labelled = test["label_mask"][0] > 0
    rows = {"ground truth": np.where(labelled, test["labels"][0], -1)}
    rows.update({m: np.where(binary_preds[m]["mask"][0], binary_preds[m]["labels"][0], -1)
                 for m in BINARY})
    _plot_labels(out / "fig4_12_static_dynamic.png", rows, ["#d62728", "#2ca02c"],
                 ["static", "dynamic"], shown,
                 "Fig 4.12: static (red) vs dynamic (green) on the returns, test sequence 0")
    gt, _ = semantic.class_labels(test["classes"][:1], test["occupancy"][:1])
    rows = {"ground truth": np.where(labelled, gt[0], -1)}
    rows.update({r: np.where(p["mask"][0], p["labels"][0], -1) for r, p in preds.items()
                 if r in (PRETRAINED[0], NO_PRETRAINING, END_TO_END)})
    _plot_labels(out / "classes_sequence.png", rows, CLASS_COLOURS, list(semantic.CLASS_NAMES),
                 shown, "4-class labels on the returns, test sequence 0")
    figures.plot_f1_curves(out / "fig5_27_semantic_f1.png",
                           {"GRU3_VO + two-layer decoder": curves["dataset2/GRU3_VO_semantic"]},
                           "Fig 5.27: dynamic-object F1, Dataset 2 (mean \u00b11 std)",
                           ylabel="F1 of dynamic cells")


def _plot_confusions(path: pathlib.Path, confusion: dict) -> None:
    import matplotlib.pyplot as plt

    names = [n[:4] for n in semantic.CLASS_NAMES]
    fig, axes = plt.subplots(len(confusion), 2, figsize=(6.4, 3.0 * len(confusion)),
                             squeeze=False)
    for r, (row, conf) in enumerate(confusion.items()):
        for c, (kind, norm) in enumerate((("row-normalised (recall)", semantic.row_normalised),
                                          ("column-normalised (precision)",
                                           semantic.column_normalised))):
            ax, mat = axes[r, c], np.asarray(norm(conf))
            ax.imshow(mat, vmin=0, vmax=1, cmap="Blues")
            for i in range(mat.shape[0]):
                for j in range(mat.shape[1]):
                    ax.text(j, i, f"{mat[i, j]:.2f}", ha="center", va="center", fontsize=7,
                            color="w" if mat[i, j] > 0.6 else "k")
            ax.set_xticks(range(len(names)), names, fontsize=7)
            ax.set_yticks(range(len(names)), names, fontsize=7)
            ax.set_xlabel("predicted", fontsize=7)
            ax.set_ylabel("true", fontsize=7)
            ax.set_title(f"{row}\n{kind}", fontsize=8)
    fig.suptitle("Fig 4.14: confusion matrices on the test scans", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_labels(path, rows: dict, colours, labels, shown, title, every: int = 2) -> None:
    """Rows of per-cell label maps `(T, H, W)` (-1 = not labelled / not counted), columns = steps."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["#ffffff", *colours])
    steps = list(range(0, len(shown), every))
    fig, axes = plt.subplots(len(rows), len(steps), figsize=(1.5 * len(steps),
                                                             1.6 * len(rows) + 0.6), squeeze=False)
    for r, (name, codes) in enumerate(rows.items()):
        for c, t in enumerate(steps):
            ax = axes[r, c]
            ax.imshow(codes[t] + 1, cmap=cmap, vmin=-0.5, vmax=len(colours) + 0.5,
                      interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t={t + 1}" + ("" if shown[t] else " (blank)"), fontsize=7)
        label = name.replace("_no_pretraining", "\nno pre-training").replace("_end_to_end",
                                                                            "\nend to end")
        axes[r, 0].set_ylabel(label, fontsize=7)
    handles = [plt.Rectangle((0, 0), 1, 1, color=col) for col in colours]
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
