"""Scene semantics by inductive transfer (thesis 4.3 and 5.5): small decoders ("heads") that read
a trained tracker's hidden state h_t and label every cell, trained with the tracker frozen, and
their scores (per-class and global IoU, confusion matrices, static/dynamic F1).

Conventions (the thesis's, with the reasons):
  * Multi-class labels follow the columns of Table 4.1: BACKGROUND (0), PEDESTRIAN (1), CYCLIST (2),
    VEHICLE (3). Background is the thesis's "static obstacle" class of 4.3.3 (buildings, poles,
    everything occupied that is not an agent); there is no "free" class because the softmax has 4
    outputs and the labels are hand-labelled laser returns.
  * Binary labels: STATIC (0), DYNAMIC (1), the positive class of every F1 (4.3.5, eq 5.6). In 4.3
    temporarily static pedestrians and cyclists are STATIC; this is the caller's labelling.
  * Which cells count (`HeadConfig.mask`): 'labelled' (4.3) = cells visible in the un-blanked
    target frame and labelled, by default its occupied cells ("classification errors
    corresponding to the visible part of the scene at x_{t+n}", the only cells a laser labels);
    'predicted' (5.5, Fig 5.26b) = visible cells the tracker predicts occupied (p > 0.5), where
    every non-DYNAMIC label, free space included, is a negative. Optional `label_mask` in the batch
    replaces the default labelled cells (e.g. zeros for unlabelled frames).
  * "No pre-training" (Table 4.1d) is the same head on the tracker left at its random
    initialisation, frozen like the others: the thesis back-propagates the classification errors
    "*only* ... through the classifier's decoder layer" (4.3.4, its emphasis) and lists
    back-propagating them "through the hidden state and time" as future work (4.3.5); its
    untrained row captures "the permanent static background and buses, characterised by long
    segments", what random recurrent features keep, and confuses the small dynamic classes. So
    that row is `train_head(..., freeze_tracker=True)` on `dtrack.filter.init_params`.
    `freeze_tracker=False` trains head and tracker together, errors reaching every tracker weight
    through time (the future-work variant; experiments.semantics reports it as an extra row).

Params are plain dicts: `{'head': ...}` while training a frozen tracker (the tracker travels in the
batch under 'tracker', so its gradient is never computed) or `{'head': ..., 'tracker': ...}`.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dtrack import filter as dt
from dtrack import metrics as _metrics
from dtrack.configs import TrackerConfig
from dtrack.conv import add_bias, conv2d_reference
from dtrack.losses import masked_bce
from dtrack.train import FitResult, TrainConfig, fit, padded_chunks, sequence_batch

BACKGROUND, PEDESTRIAN, CYCLIST, VEHICLE = 0, 1, 2, 3
CLASS_NAMES = ("background", "pedestrian", "cyclist", "vehicle")
STATIC, DYNAMIC = 0, 1


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """A semantic decoder on the hidden state (static under jit).

    kind: 'softmax' (4.3 multi-class: one kernel x kernel convolution to `num_classes` logits),
      'sigmoid' (4.3 binary: the same convolution to one dynamic logit) or 'mlp' (5.5: convolution
      to `hidden_features` sigmoid maps, then an `out_kernel` convolution to one dynamic logit).
    features: hidden maps read: 'decoder' (those the tracker's occupancy decoder reads, so the _48
      models give the full state and the _16 ones the last layer, as Table 4.1c), 'all', 'last'.
    mask: cells the loss counts, 'labelled' (4.3) or 'predicted' (5.5); see the module docstring.
    hidden_features / out_kernel: of the 'mlp' head; the thesis gives neither, 16 maps and a 1x1
      output are our choice (the 7x7 first layer keeps the 4.3 receptive field).
    """

    kind: str = "softmax"
    num_classes: int = 4
    kernel: int = 7
    features: str = "decoder"
    mask: str = "labelled"
    hidden_features: int = 16
    out_kernel: int = 1

    def __post_init__(self):
        for name, value, allowed in (("kind", self.kind, ("softmax", "sigmoid", "mlp")),
                                     ("features", self.features, ("decoder", "all", "last")),
                                     ("mask", self.mask, ("labelled", "predicted"))):
            if value not in allowed:
                raise ValueError(f"HeadConfig.{name} must be one of {allowed}, got {value!r}")
        if self.kernel % 2 == 0 or self.out_kernel % 2 == 0:
            raise ValueError(f"HeadConfig kernels must be odd, got kernel={self.kernel}, "
                             f"out_kernel={self.out_kernel}")
        if self.kind == "softmax" and self.num_classes < 2:
            raise ValueError(f"a softmax head needs num_classes >= 2, got {self.num_classes}")

    @property
    def binary(self) -> bool:
        return self.kind != "softmax"


def multiclass_head(num_classes: int = 4, kernel: int = 7) -> HeadConfig:
    """Thesis 4.3: one 7x7 convolution of the full hidden state to a 4-way softmax."""
    return HeadConfig("softmax", num_classes, kernel)


def binary_head(kernel: int = 7) -> HeadConfig:
    """Thesis 4.3, static vs dynamic: the same convolution to one sigmoid output, no weights."""
    return HeadConfig("sigmoid", 1, kernel)


def decoder_head(hidden_features: int = 16, kernel: int = 7, out_kernel: int = 1) -> HeadConfig:
    """Thesis 5.5: two-layer sigmoid decoder, loss masked by visibility and predicted occupancy."""
    return HeadConfig("mlp", 1, kernel, mask="predicted", hidden_features=hidden_features,
                      out_kernel=out_kernel)


# ----------------------------------------------------------------------------- the head
def head_inputs(cfg: TrackerConfig, head: HeadConfig, hidden: jax.Array) -> jax.Array:
    """The maps of `hidden` (..., H, W, sum C_l) (from `dt.run_hidden`) that `head` reads."""
    source = head.features
    if source == "decoder":
        source = "all" if cfg.decode == "all" else "last"
    return hidden if source == "all" else hidden[..., -cfg.layers[-1].features:]


def in_features(cfg: TrackerConfig, head: HeadConfig) -> int:
    if head.features == "all" or (head.features == "decoder" and cfg.decode == "all"):
        return sum(cfg.hidden_features)
    return cfg.layers[-1].features


def _conv_params(key, k, cin, cout):
    lim = math.sqrt(6.0 / (k * k * (cin + cout)))  # Glorot uniform, as dtrack.cell
    return {"w": jax.random.uniform(key, (k, k, cin, cout), jnp.float32, -lim, lim),
            "b": jnp.zeros((cout,), jnp.float32)}


def init_head(key: jax.Array, head: HeadConfig, n_in: int) -> dict:
    """Head parameters reading `n_in` maps (see `in_features`)."""
    if head.kind == "mlp":
        k1, k2 = jax.random.split(key)
        return {"hidden": _conv_params(k1, head.kernel, n_in, head.hidden_features),
                "out": _conv_params(k2, head.out_kernel, head.hidden_features, 1)}
    return {"out": _conv_params(key, head.kernel, n_in, head.num_classes if not head.binary
                                else 1)}


def apply_head(params: dict, head: HeadConfig, feats: jax.Array,
               conv: Callable = conv2d_reference) -> jax.Array:
    """Logits from features `(..., H, W, C)`: `(..., H, W, K)` for 'softmax', `(..., H, W)` (of
    DYNAMIC) for the binary heads.

    The head runs once on the stacked states of every step, outside the tracker's `lax.scan`, so
    it uses JAX's own convolution gradients (`dtrack.conv.conv2d_reference`), which XLA:CPU runs
    faster there than `conv2d`'s scan-friendly ones; `conv` replaces it (the benchmark times
    both)."""
    x = feats
    if head.kind == "mlp":
        x = jax.nn.sigmoid(add_bias(conv(x, params["hidden"]["w"]), params["hidden"]["b"]))
    logits = add_bias(conv(x, params["out"]["w"]), params["out"]["b"])
    return logits[..., 0] if head.binary else logits


# ----------------------------------------------------------------------------- losses
def class_weights(labels, mask, num_classes: int = 4) -> jax.Array:
    """Inverse class frequency over the labelled training cells (thesis 4.3.4): `w_k = N / n_k`
    with `n_k` the masked cells of class k and N all masked cells; 0 for a class that never occurs
    (it never enters the loss). Only ratios matter: `weighted_cross_entropy` divides by the sum of
    the weights it applies. labels, mask: `(...)` int classes and {0, 1}."""
    sel = jnp.asarray(mask, jnp.float32) > 0.5
    counts = jnp.zeros(num_classes, jnp.float32).at[jnp.where(sel, labels, 0).ravel()].add(
        sel.ravel().astype(jnp.float32))
    total = jnp.sum(counts)
    return jnp.where(counts > 0, total / jnp.where(counts > 0, counts, 1.0), 0.0)


def weighted_cross_entropy(logits: jax.Array, labels: jax.Array, mask: jax.Array,
                           weights: jax.Array | None = None) -> jax.Array:
    """`sum_i m_i w_{c_i} CE_i / sum_i m_i w_{c_i}` (Torch's weighted ClassNLL mean); 0 with no
    counted cell. logits `(..., K)`, labels `(...)` int (anything where mask is 0), mask `(...)`."""
    sel = jnp.asarray(mask, jnp.float32) > 0.5
    safe = jnp.where(sel, labels, 0)
    nll = -jnp.take_along_axis(jax.nn.log_softmax(logits), safe[..., None], -1)[..., 0]
    w = sel.astype(jnp.float32) * (1.0 if weights is None else jnp.asarray(weights)[safe])
    return jnp.sum(jnp.where(sel, w * nll, 0.0)) / jnp.maximum(jnp.sum(w), 1e-12)


def loss_mask(head: HeadConfig, batch: dict, occupancy_logits: jax.Array) -> jax.Array:
    """Cells the loss and the scores count, `(B, T, H, W)` bool: visible in the target frame and
    labelled ('labelled'), or visible, labelled if `label_mask` is given, and predicted occupied,
    p > 0.5 <=> logit > 0 ('predicted')."""
    visible = batch["visibility"] > 0.5
    if "label_mask" in batch:
        labelled = batch["label_mask"] > 0.5
    else:
        labelled = batch["occupancy"] > 0.5 if head.mask == "labelled" else True
    mask = visible & labelled
    return mask & (occupancy_logits > 0) if head.mask == "predicted" else mask


def tracker_outputs(cfg: TrackerConfig, tracker: dict, batch: dict) -> tuple[jax.Array, jax.Array]:
    """Run the tracker on the batch schedule: `(occupancy logits (B, T, H, W), hidden states
    (B, T, H, W, sum C_l))`. Jittable; with a frozen tracker a caller may store them in the batch
    as 'occupancy_logits' and 'hidden' to skip the tracker at every step."""
    obs = dt.batch_inputs(batch)
    state = dt.init_state(cfg, obs.shape[:-4])
    ego = batch.get("ego") if cfg.ego_warp else None
    logits, hidden, _ = dt.run_hidden(cfg, tracker, obs, ego, state, batch.get("layout"))
    return logits, hidden


def class_labels(classes, occupancy) -> tuple[np.ndarray, np.ndarray]:
    """Multi-class labels of the observed returns from per-cell classes coded 0 = no labelled
    object, k = class k - 1 (the junction simulator's and a hand-labelled log's coding):
    `(labels (..., H, W) int32, labelled (..., H, W) uint8)`, labelled = occupied and classed.
    A return with no labelled object behind it (a boundary cell) is left out."""
    classes = np.asarray(classes).astype(np.int32)
    labelled = (np.asarray(occupancy) > 0) & (classes > 0)
    return np.where(labelled, classes - 1, 0), labelled.astype(np.uint8)


_tracker_outputs_jit = jax.jit(tracker_outputs, static_argnums=0)


def frozen_outputs(cfg: TrackerConfig, tracker: dict, data: dict, shown: np.ndarray,
                   chunk: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A frozen tracker's occupancy logits `(N, T, H, W)` float32 and hidden states
    `(N, T, H, W, C)` float16 over a dataset (`dtrack.train.sequence_batch`'s fields) on the
    schedule `shown`, computed once so that every head step reads them instead of running the
    tracker. float16 halves the host memory; the heads compute in float32."""
    logits, hidden = [], []
    for idx, real in padded_chunks(len(data["ego"]), chunk):
        occ, h = _tracker_outputs_jit(cfg, tracker, sequence_batch(data, idx, shown))
        logits.append(np.asarray(occ)[:real])
        hidden.append(np.asarray(h, np.float16)[:real])
    return np.concatenate(logits), np.concatenate(hidden)


def _forward(cfg, head, params, batch):
    if "tracker" in params:  # trained jointly (the end-to-end variant)
        occ, hidden = tracker_outputs(cfg, params["tracker"], batch)
    elif "hidden" in batch:
        occ, hidden = batch["occupancy_logits"], batch["hidden"]
    else:
        occ, hidden = tracker_outputs(cfg, batch["tracker"], batch)
    if "tracker" not in params:  # frozen: errors reach only the head
        occ, hidden = jax.lax.stop_gradient((occ, hidden))
    return occ, apply_head(params["head"], head, head_inputs(cfg, head, hidden))


def semantic_loss(cfg: TrackerConfig, head: HeadConfig, params: dict, batch: dict,
                  weights: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """Loss of the head at every step of the batch's sequences (the tracking schedule, so the
    head must label objects through occlusion, thesis 4.3.4).

    params: `{'head'}` (frozen tracker, `batch['tracker']` or precomputed `batch['hidden']`,
      `batch['occupancy_logits']`) or `{'head', 'tracker'}` (tracker trained too).
    batch: `visibility`, `occupancy` `(B, T, H, W)`, `shown` `(T,)`, `labels` `(B, T, H, W)` int,
      optional `label_mask` `(B, T, H, W)`, `ego` `(B, T, 3)`, `layout`, `keep` as in
      `dt.sequence_loss`.
    weights: `(K,)` class weights of the softmax head (`class_weights`), None for none.
    Returns the scalar loss and `{'accuracy', 'cells'}` over the counted cells.
    """
    occ, logits = _forward(cfg, head, params, batch)
    mask = loss_mask(head, batch, occ)
    labels = batch["labels"]
    if head.binary:
        target = (labels == DYNAMIC).astype(jnp.float32)
        loss = masked_bce(logits, target, mask.astype(jnp.float32))
        correct = (logits > 0) == (target > 0.5)
    else:
        loss = weighted_cross_entropy(logits, labels, mask, weights)
        correct = jnp.argmax(logits, -1) == labels
    cells = jnp.sum(mask)
    acc = jnp.sum(correct & mask) / jnp.maximum(cells, 1)
    return loss, {"accuracy": acc, "cells": cells.astype(jnp.float32)}


@partial(jax.jit, static_argnums=(0, 1))
def predict(cfg: TrackerConfig, head: HeadConfig, params: dict, batch: dict) -> dict:
    """Head outputs on a batch (params `{'head', 'tracker'}` as returned by `train_head`):
    `probs` `(B, T, H, W, K)` class probabilities or `(B, T, H, W)` P(DYNAMIC), `labels` the
    decision (argmax, or p > 0.5), `occupancy` `(B, T, H, W)` tracker probabilities and `mask` the
    cells `semantic_loss` counts (score on those)."""
    occ, logits = _forward(cfg, head, {k: params[k] for k in ("head", "tracker")}, batch)
    probs = jax.nn.sigmoid(logits) if head.binary else jax.nn.softmax(logits)
    decision = (probs > 0.5).astype(jnp.int32) if head.binary else jnp.argmax(probs, -1)
    return {"probs": probs, "labels": decision, "occupancy": jax.nn.sigmoid(occ),
            "mask": loss_mask(head, batch, occ)}


def train_head(key: jax.Array, cfg: TrackerConfig, head: HeadConfig, tracker: dict, make_batch,
               n_train: int, n_val: int, train_cfg: TrainConfig = TrainConfig(), *,
               freeze_tracker: bool = True, weights=None, head_params: dict | None = None,
               ckpt_dir=None, progress: bool = False, fingerprint: dict | None = None,
               desc: str = "semantic head") -> tuple[dict, FitResult]:
    """Train a semantic head with `dtrack.train.fit` (Adagrad 0.01 by default, as the thesis;
    early stopping on the validation loss).

    Args:
      key: initialises the head (unless `head_params` is given).
      tracker: tracker params; pre-trained, or `dt.init_params(...)` for the no-pre-training row
        (frozen) and the end-to-end variant (`freeze_tracker=False`).
      make_batch: `(split, indices) -> batch` as in `semantic_loss` (without 'tracker').
      freeze_tracker: True: only the head is differentiated and updated (the tracker goes in the
        batch, under stop_gradient). False: tracker and head are trained together.
      weights: `(K,)` class weights for the softmax head (thesis: `class_weights` of the training
        labels); must be None for binary heads (the thesis uses none).
      fingerprint: the run's identity beyond `train_cfg` (data, schedule, models), stored with
        the checkpoints by `dtrack.train.fit`.
      desc: the progress bar's label (which head, on which tracker).
    Returns:
      `({'head', 'tracker'}, FitResult)`: the best params by validation loss (the tracker
      unchanged when frozen) and the fit result with its `history`.
    """
    if weights is not None and head.binary:
        raise ValueError("class weights are only used by the softmax head (thesis 4.3.4)")
    hp = head_params if head_params is not None else init_head(key, head, in_features(cfg, head))
    w = None if weights is None else jnp.asarray(weights, jnp.float32)

    def loss_fn(params, batch, _key):
        return semantic_loss(cfg, head, params, batch, w)

    if freeze_tracker:
        init, batches = {"head": hp}, lambda split, idx: {**make_batch(split, idx),
                                                          "tracker": tracker}
    else:
        init, batches = {"head": hp, "tracker": tracker}, make_batch
    result = fit(init, loss_fn, batches, n_train, n_val, train_cfg, ckpt_dir=ckpt_dir,
                 progress=progress, fingerprint=fingerprint, desc=desc)
    return {"tracker": tracker, **result.params}, result


# ----------------------------------------------------------------------------- scores
def confusion_matrix(pred, labels, mask, num_classes: int = 4) -> jax.Array:
    """`(K, K)` int32 counts of counted cells, row = true class, column = predicted class."""
    sel = (jnp.asarray(mask, jnp.float32) > 0.5).ravel()
    idx = jnp.where(sel, jnp.asarray(labels).ravel() * num_classes + jnp.asarray(pred).ravel(), 0)
    counts = jnp.zeros(num_classes * num_classes, jnp.int32).at[idx].add(sel.astype(jnp.int32))
    return counts.reshape(num_classes, num_classes)


def _normalise(conf, axis):
    conf = jnp.asarray(conf, jnp.float32)
    total = jnp.sum(conf, axis=axis, keepdims=True)
    return jnp.where(total > 0, conf / jnp.where(total > 0, total, 1.0), 0.0)


def row_normalised(conf) -> jax.Array:
    """Rows sum to 1 (recall on the diagonal, Fig 4.14 left); a class never true gives 0s."""
    return _normalise(conf, 1)


def column_normalised(conf) -> jax.Array:
    """Columns sum to 1 (precision on the diagonal, Fig 4.14 right); never predicted gives 0s."""
    return _normalise(conf, 0)


def class_iou(conf) -> jax.Array:
    """`(K,)` IoU_k = TP / (TP + FP + FN) = C_kk / (row_k + col_k - C_kk); NaN for a class that is
    neither true nor predicted anywhere."""
    conf = jnp.asarray(conf, jnp.float32)
    tp = jnp.diag(conf)
    union = conf.sum(0) + conf.sum(1) - tp
    return jnp.where(union > 0, tp / jnp.where(union > 0, union, 1.0), jnp.nan)


def global_iou(conf) -> jax.Array:
    """IoU of "all classes combined" (Table 4.1 caption): TP, FP and FN pooled over classes,
    `sum_k C_kk / sum_k (row_k + col_k - C_kk)` = acc / (2 - acc). Not the class mean: in Table
    4.1a the mean of 0.90, 0.94, 0.58, 0.98 is 0.85, the Global column says 0.93."""
    conf = jnp.asarray(conf, jnp.float32)
    tp = jnp.trace(conf)
    union = 2.0 * jnp.sum(conf) - tp
    return jnp.where(union > 0, tp / jnp.where(union > 0, union, 1.0), jnp.nan)


def merged_iou(conf, classes) -> jax.Array:
    """IoU of a union of classes scored as one (e.g. pedestrian + cyclist, Table 4.1 caption)."""
    conf = jnp.asarray(conf, jnp.float32)
    inside = np.zeros(conf.shape[0], bool)
    inside[list(classes)] = True
    tp = jnp.sum(conf[inside][:, inside])
    union = jnp.sum(conf[inside]) + jnp.sum(conf[:, inside]) - tp
    return jnp.where(union > 0, tp / jnp.where(union > 0, union, 1.0), jnp.nan)


def iou_table(conf, names=CLASS_NAMES) -> dict[str, float]:
    """`{class name: IoU, ..., 'global': global IoU}` as Python floats, for metrics JSON."""
    ious = np.asarray(class_iou(conf))
    return {**{n: float(v) for n, v in zip(names, ious)}, "global": float(global_iou(conf))}


def dynamic_scores(prob, labels, mask, threshold: float = 0.5, *,
                   empty_f1: float = 0.0) -> _metrics.FrameScores:
    """Per-frame precision, recall and F1 of the DYNAMIC class on counted cells (thesis 4.3.5:
    threshold 0.5; Fig 5.27: mean and std per step via `metrics.f1_curve`). A frame with no
    dynamic cell, true or predicted, gets `empty_f1` (0: the thesis notes such frames lower it)."""
    target = (jnp.asarray(labels) == DYNAMIC).astype(jnp.float32)
    return _metrics.frame_scores(prob, target, mask, threshold, empty_f1=empty_f1)


__all__ = ["BACKGROUND", "PEDESTRIAN", "CYCLIST", "VEHICLE", "CLASS_NAMES", "STATIC", "DYNAMIC",
           "HeadConfig", "multiclass_head", "binary_head", "decoder_head", "head_inputs",
           "in_features", "init_head", "apply_head", "class_weights", "weighted_cross_entropy",
           "loss_mask", "tracker_outputs", "semantic_loss", "predict", "train_head",
           "confusion_matrix", "row_normalised", "column_normalised", "class_iou", "global_iou",
           "merged_iou", "iou_table", "dynamic_scores"]
