"""The thesis's figure types, shared by the tracking experiments: F1-versus-time curves with
their +-1 std (bands, or error bars when many curves share a plot) and the blanked span shaded
(Fig 4.8, 5.12, 5.15, 6.15), and qualitative sequences coloured TP / FP / FN (Fig 5.13, 5.16,
6.10)."""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from dtrack import metrics  # noqa: E402

# Codes of dtrack.metrics.tp_fp_fn_image: 0 TN, 1 TP, 2 FP, 3 FN, 4 not visible; the thesis's
# colours (Fig 5.13): TP green, FP blue, FN red.
OUTCOME_COLOURS = ["#ffffff", "#2ca02c", "#1f77b4", "#d62728", "#d9d9d9"]
OUTCOME_LABELS = ["free (TN)", "TP", "FP", "FN", "not visible"]
_OUTCOME_CMAP = ListedColormap(OUTCOME_COLOURS)


def _shade_blanked(ax, blanked: np.ndarray) -> None:
    blanked = np.asarray(blanked, bool)
    t = np.arange(1, len(blanked) + 1)
    start = None
    for i, b in enumerate(list(blanked) + [False]):
        if b and start is None:
            start = i
        if not b and start is not None:
            ax.axvspan(t[start] - 0.5, t[i - 1] + 0.5, color="0.9", zorder=0)
            start = None


def plot_f1_curves(path: pathlib.Path, curves: dict[str, dict], title: str,
                   ylabel: str = "F1 (visible cells)", xlabel: str = "time step",
                   max_bands: int = 3) -> None:
    """curves: label -> {'f1_mean', 'f1_std', 'blanked'} (the metrics.json entry).

    Up to `max_bands` curves show their +-1 std as shaded bands; with more, overlapping bands
    would merge into one area that hides the differences (Fig 4.8 has seven curves), so each
    curve shows its spread as error bars, shifted sideways a little per curve."""
    fig, ax = plt.subplots(figsize=(6, 4))
    bands = len(curves) <= max_bands
    dodge = 0.0 if bands else 0.5 / len(curves)
    blanked = None
    for i, (label, c) in enumerate(curves.items()):
        m, s = np.asarray(c["f1_mean"], float), np.asarray(c["f1_std"], float)
        s = np.nan_to_num(s)
        t = np.arange(1, len(m) + 1) + dodge * (i - (len(curves) - 1) / 2)
        lo, hi = np.clip(m - s, 0, 1), np.clip(m + s, 0, 1)
        if bands:
            (line,) = ax.plot(t, m, marker="o", ms=3, label=label)
            ax.fill_between(t, lo, hi, color=line.get_color(), alpha=0.2)
        else:
            ax.errorbar(t, m, yerr=[m - lo, hi - m], marker="o", ms=3, lw=1.2, elinewidth=0.7,
                        capsize=1.5, label=label)
        blanked = c["blanked"]
    if blanked is not None:
        _shade_blanked(ax, blanked)
        ax.text(0.99, 0.02, "grey: input blanked", transform=ax.transAxes, ha="right",
                fontsize=8, color="0.4")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _input_image(vis: np.ndarray, occ: np.ndarray) -> np.ndarray:
    img = np.full(vis.shape, 0.75)  # unobserved: grey
    img[vis > 0.5] = 1.0  # free
    img[occ > 0.5] = 0.0  # laser return
    return img


def _draw_input(ax, visibility: np.ndarray, occupancy: np.ndarray, shown: bool) -> None:
    if shown:
        ax.imshow(_input_image(visibility, occupancy), cmap="gray", vmin=0, vmax=1)
    else:
        ax.imshow(np.full(visibility.shape, 0.5), cmap="gray", vmin=0, vmax=1)
        ax.text(0.5, 0.5, "no input", transform=ax.transAxes, ha="center", va="center",
                color="w", fontsize=8)


def plot_sequence(path: pathlib.Path, *, visibility: np.ndarray, occupancy: np.ndarray,
                  shown: np.ndarray, outcomes: dict[str, np.ndarray], ego: np.ndarray,
                  title: str, every: int = 2,
                  sensor_cell: tuple[float, float] | None = None) -> None:
    """Rows: the input, then one row of TP/FP/FN maps per model; columns: time steps.

    visibility/occupancy: (T, H, W) of the sequence (the input row shows 'no input' where
    blanked); outcomes: model -> (T, H, W) codes of `dtrack.metrics.tp_fp_fn_image`;
    ego: (T, 3) motion of each step, written above its column (metres, degrees).
    sensor_cell: (row, col) of the sensor marker; None = the grid centre.
    """
    steps = list(range(0, len(shown), every))
    rows = 1 + len(outcomes)
    fig, axes = plt.subplots(rows, len(steps), figsize=(1.6 * len(steps), 1.7 * rows + 0.6),
                             squeeze=False)
    for c, t in enumerate(steps):
        ax = axes[0, c]
        _draw_input(ax, visibility[t], occupancy[t], shown[t])
        turn = np.degrees(ego[t, 2])
        ax.set_title(f"t={t + 1}\ndx={ego[t, 0]:+.2f} m d\u03b8={turn:+.0f}\u00b0", fontsize=7)
        for r, (name, codes) in enumerate(outcomes.items(), start=1):
            axes[r, c].imshow(codes[t], cmap=_OUTCOME_CMAP, vmin=-0.5, vmax=4.5,
                              interpolation="nearest")
            if c == 0:
                axes[r, c].set_ylabel(name, fontsize=8)
        for r in range(rows):
            h, w = visibility[t].shape
            s_i, s_j = ((h - 1) / 2, (w - 1) / 2) if sensor_cell is None else sensor_cell
            axes[r, c].plot([s_j], [s_i], marker="^", color="orange", ms=4)
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
    axes[0, 0].set_ylabel("input", fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=col, ec="k", lw=0.3) for col in OUTCOME_COLOURS]
    fig.legend(handles, OUTCOME_LABELS, loc="lower center", ncol=5, fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_example_sequences(out: pathlib.Path, test: dict, probs: dict[str, np.ndarray], name: str,
                           shown: np.ndarray, n_examples: int, *, every: int = 2,
                           sensor_cell: tuple[float, float] | None = None) -> None:
    """`plot_sequence` of the first `n_examples` sequences of a test set (uint8 `visibility`,
    `occupancy` (N, T, H, W) and `ego` (N, T, 3)) with every model's TP/FP/FN, to
    `out/sequence_<name>_<k>.png`; `probs`: model -> (N, T, H, W) probabilities."""
    for k in range(min(n_examples, len(test["ego"]))):
        vis = test["visibility"][k].astype(np.float32)
        occ = test["occupancy"][k].astype(np.float32)
        outcomes = {m: np.asarray(metrics.tp_fp_fn_image(p[k], occ, vis))
                    for m, p in probs.items()}
        plot_sequence(out / f"sequence_{name}_{k}.png", visibility=vis, occupancy=occ,
                      shown=shown, outcomes=outcomes, ego=test["ego"][k],
                      title=f"{name}, test sequence {k}: input, then TP/FP/FN per model",
                      every=every, sensor_cell=sensor_cell)


def _outcomes_on_layout(codes: np.ndarray, layout: np.ndarray | None) -> np.ndarray:
    """RGB image of TP/FP/FN codes with the road layout (surface light grey, markings darker)
    drawn underneath the free and not-visible cells."""
    rgb = np.asarray(matplotlib.colors.to_rgba_array(OUTCOME_COLOURS))[codes][..., :3]
    if layout is not None:
        under = np.ones(codes.shape + (3,))
        under[layout[..., 0] > 0.5] = 0.85
        under[layout[..., 1] > 0.5] = 0.6
        background = (codes == 0) | (codes == 4)
        shade = np.where(codes[..., None] == 4, 0.85, 1.0)
        rgb = np.where(background[..., None], under * shade, rgb)
    return rgb


def plot_layout_sequence(path: pathlib.Path, *, layout: np.ndarray, visibility: np.ndarray,
                         occupancy: np.ndarray, unoccluded: np.ndarray, shown: np.ndarray,
                         outcomes: dict[str, np.ndarray], title: str, every: int = 2,
                         sensor: tuple[float, float] | None = None) -> None:
    """Chapter 6 qualitative sequences (Fig 6.10, 6.11, 6.21, 6.22). Rows: the input, the ground
    truth (every object, seen or not) over the layout, then per model its TP/FP/FN map over the
    layout; columns: time steps.

    layout: (H, W, C) with channel 0 the road surface and channel 1 the markings;
    visibility/occupancy/unoccluded: (T, H, W); outcomes: model -> (T, H, W) codes of
    `dtrack.metrics.tp_fp_fn_image`; sensor: (row, col) of the sensor, drawn as a marker.
    """
    steps = list(range(0, len(shown), every))
    rows = 2 + len(outcomes)
    fig, axes = plt.subplots(rows, len(steps), figsize=(1.5 * len(steps), 1.6 * rows + 0.6),
                             squeeze=False)
    truth_codes = np.where(unoccluded > 0.5, 1, 0)
    for c, t in enumerate(steps):
        ax = axes[0, c]
        _draw_input(ax, visibility[t], occupancy[t], shown[t])
        ax.set_title(f"t={t + 1}", fontsize=7)
        axes[1, c].imshow(_outcomes_on_layout(truth_codes[t], layout), interpolation="nearest")
        for r, codes in enumerate(outcomes.values(), start=2):
            axes[r, c].imshow(_outcomes_on_layout(codes[t], layout), interpolation="nearest")
        for r in range(rows):
            if sensor is not None:
                axes[r, c].plot([sensor[1]], [sensor[0]], marker="^", color="orange", ms=4,
                                clip_on=False)
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
    for r, name in enumerate(["input", "ground truth", *outcomes]):
        axes[r, 0].set_ylabel(name, fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=col, ec="k", lw=0.3) for col in OUTCOME_COLOURS]
    fig.legend(handles, OUTCOME_LABELS, loc="lower center", ncol=5, fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(path, dpi=100)
    plt.close(fig)
