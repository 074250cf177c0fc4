"""Predicting the localisation envelope of visual teach and repeat (thesis chapter 3, Table 3.1).

Reproduces Table 3.1 (F1 at 25 matched landmarks) for Scenario I (Route A repeats split into train
and test; BoW vs the distance-along-path baseline DAP), II (train A, test B) and III (train B,
test A), plus a model without appearance (x = [d, c]); Figs 3.6 and 3.9-3.11 (localisation
quality along the routes); and the envelope as a 2D cost map (mean and std) around both routes.

One deviation from the thesis: by default the GP is fitted to sqrt(y), not to the count y, and its
prediction is squared back (`gpenv.envelope.target_transform`, `to_counts`; `--target count`
fits y as the thesis does). Table 3.1's F1 is unchanged in meaning: a place counts as localised when the
predicted count is at least 25.

    python -m experiments.localisation            # quick: ~4 min on one core when nothing is cached
    python -m experiments.localisation smoke      # seconds, tiny images (used by the tests)
    python -m experiments.localisation paper      # denser repeats, larger vocabulary

Writes results/localisation/<preset>/metrics.json (docs/results_format.md) beside its PNG figures.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

import gpenv
from gpenv import costmap, features
from gpenv.envelope import RouteData, f1_score, route_data, to_counts
from experiments.envelope_study import SETTINGS, StudyFields, fit_model, settings_of
from sims.teach_repeat import plots
from sims.teach_repeat.collect import CollectConfig, collect_route, run_scene, vocabulary_descriptors
from sims.teach_repeat.localiser import localise, make_keyframe
from sims.teach_repeat.park import build_park
from sims.teach_repeat.renderer import render
from sims.teach_repeat.routes import ROUTES

THESIS_F1 = {"scenario_I": {"bow": 0.949, "dap": 0.939}, "scenario_II": {"bow": 0.915},
             "scenario_III": {"bow": 0.799}}


@dataclasses.dataclass(frozen=True)
class Config(StudyFields):
    preset: str = "quick"  # results go to <out>/localisation/<preset>/
    out: str = "results"  # root folder of the results
    figures: bool = True


PRESETS = {
    "smoke": ("seconds: tiny images, sparse frames",
              Config(preset="smoke", **settings_of(SETTINGS["smoke"]))),
    "quick": ("default, ~4 min on one core (renders, then caches them)", Config()),
    "paper": ("repeat frames every 0.5 m, 256 words, 16 restarts",
              Config(preset="paper", **settings_of(SETTINGS["paper"]))),
}


def scenario(train: RouteData, test: RouteData, models: tuple[str, ...], cfg: Config) -> dict:
    """Fits each model on `train`, predicts `test`; scores, predictions and hyperparameters."""
    out = {}
    for model in models:
        fitted = fit_model(model, train, cfg)
        pred = gpenv.predict(fitted, test.inputs(model)[0])
        mean, std = to_counts(pred.mean, pred.std_noisy, cfg.target)
        scores = f1_score(test.y, mean, cfg.threshold)
        scores["rmse"] = float(np.sqrt(np.mean((mean - test.y) ** 2)))
        hyper = {f"l_{k}": v for k, v in fitted.lengthscales_by_block().items()}
        # signal and noise std in the units of the fitted target (sqrt of matches for "sqrt")
        hyper.update(signal_std=float(fitted.params.signal_std), noise_std=float(fitted.params.noise_std))
        out[model] = {"scores": scores, "mean": mean, "std": std, "fitted": fitted, "hyper": hyper}
    return out


def match_statistics(data: RouteData, taught_length: float) -> dict[str, float]:
    y = data.y
    return {"n_frames": int(len(y)), "length_m": float(taught_length), "n_keyframes": int(len(data.keyframe_s)),
            "min": float(y.min()), "max": float(y.max()), "mean": float(y.mean()), "median": float(np.median(y)),
            "frac_below_20": float(np.mean(y < 20)), "frac_above_80": float(np.mean(y > 80)),
            "frac_localised": float(np.mean(y >= 25)),
            "landmarks_per_keyframe": float(np.mean(data.n_landmarks))}


def repeat_spread(data: RouteData, edges=(0, 15, 40, 100, np.inf)) -> dict[str, dict[str, float]]:
    """Spread of y across the repeats at one keyframe, by the keyframe's mean count.

    For each band `[lo, hi)` of the mean of y over the repeat frames of a keyframe: the median over
    those keyframes of the std of y and of the std of sqrt(y) (what `target_transform` rests on).
    """
    ks = np.unique(data.keyframe)
    groups = [data.y[data.keyframe == k] for k in ks]
    mean = np.array([g.mean() for g in groups])
    out = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = np.nonzero((mean >= lo) & (mean < hi))[0]
        if len(sel):
            out[f"mean_{lo}_{hi}"] = {"keyframes": int(len(sel)),
                                      "std_y": float(np.median([groups[i].std() for i in sel])),
                                      "std_sqrt_y": float(np.median([np.sqrt(groups[i]).std() for i in sel]))}
    return out


def _predictor(fitted, target: str):
    def predict(x):
        p = gpenv.predict(fitted, x)
        return to_counts(p.mean, p.std_noisy, target)
    return predict


def main(cfg: Config, command: str | None = None) -> dict:
    t0 = time.perf_counter()
    out = Path(cfg.out) / "localisation" / cfg.preset
    out.mkdir(parents=True, exist_ok=True)
    cache = None if cfg.cache_dir is None else Path(cfg.cache_dir).expanduser()
    col = cfg.collect
    world = build_park(col.world_seed, n_far_trees=col.n_far_trees)
    say = lambda msg: print(f"[{time.perf_counter() - t0:7.1f}s] {msg}", flush=True)  # noqa: E731
    desc, start = vocabulary_descriptors(col, cache_dir=cache, world=world)
    vocab = features.build_vocabulary(desc, cfg.n_words, iterations=cfg.vocab_iterations, seed=cfg.seed)
    if cfg.use_idf:
        vocab = features.with_idf(vocab, [desc[a:b] for a, b in zip(start[:-1], start[1:])])
    say(f"vocabulary: {vocab.size} words from {len(desc)} route-C descriptors")
    data, stats, raw = {}, {}, {}
    for name in ("A", "B"):
        taught, repeats = collect_route(name, col, cache_dir=cache, world=world,
                                        progress=lambda r, i, n: say(f"route {r}: repeat {i}/{n}"))
        raw[name] = (taught, repeats)
        data[name] = route_data(name, taught, repeats, vocab, cfg.use_idf)
        stats[f"route_{name}"] = match_statistics(data[name], ROUTES[name].length)
        stats[f"route_{name}"]["repeat_spread"] = repeat_spread(data[name])
        say(f"route {name}: {stats[f'route_{name}']}")
    render_s = time.perf_counter() - t0
    train_I = np.isin(data["A"].offset, cfg.train_offsets)
    results = {
        "scenario_I": scenario(data["A"].subset(train_I), data["A"].subset(~train_I),
                               ("bow", "dap", "no_appearance"), cfg),
        "scenario_II": scenario(data["A"], data["B"], ("bow", "no_appearance"), cfg),
        "scenario_III": scenario(data["B"], data["A"], ("bow", "no_appearance"), cfg),
    }
    tests = {"scenario_I": data["A"].subset(~train_I), "scenario_II": data["B"], "scenario_III": data["A"]}
    for sc, res in results.items():
        say(f"{sc}: " + ", ".join(f"{m} F1={r['scores']['f1']:.3f}" for m, r in res.items()))
    maps = {"A": costmap.envelope_costmap(_predictor(results["scenario_I"]["bow"]["fitted"], cfg.target), data["A"].path,
                                          data["A"].keyframe_s, keyframe_bow=data["A"].keyframe_bow,
                                          cell_size=cfg.costmap_cell, max_offset=cfg.costmap_max_offset),
            "B": costmap.envelope_costmap(_predictor(results["scenario_II"]["bow"]["fitted"], cfg.target), data["B"].path,
                                          data["B"].keyframe_s, keyframe_bow=data["B"].keyframe_bow,
                                          cell_size=cfg.costmap_cell, max_offset=cfg.costmap_max_offset)}
    if cfg.figures:
        _figures(out, data, tests, results, maps, cfg.threshold)
        for name, (taught, repeats) in raw.items():
            _keyframe_examples(out / f"fig3_7_keyframes_route{name}.png", name, taught, repeats, world, col)
    metrics = {
        "experiment": "localisation", "preset": cfg.preset,
        "command": command if command is not None else shlex.join(sys.orig_argv),
        "seeds": [cfg.seed], "runtime_s": round(time.perf_counter() - t0, 1),
        "package_version": importlib.metadata.version("predictive-sensing"),
        "tables": _tables(results, stats, vocab, len(desc), maps, render_s, cfg),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    say(f"wrote {out / 'metrics.json'}")
    return metrics


def _figures(out: Path, data, tests, results, maps, threshold) -> None:
    plots.routes_figure(out / "fig3_6_ground_truth.png",
                        {k: (v.path.dense_xy, v.xy, v.y) for k, v in data.items()})
    titles = {"scenario_I": "Fig 3.9 Scenario I: Route A, held-out repeats",
              "scenario_II": "Fig 3.10 Scenario II: train Route A, test Route B",
              "scenario_III": "Fig 3.11 Scenario III: train Route B, test Route A"}
    for sc, res in results.items():
        t = tests[sc]
        panels = {"ground truth": t.y, **{f"{m} (F1 {r['scores']['f1']:.2f})": r["mean"] for m, r in res.items()}}
        plots.quality_figure(out / f"fig_{sc}.png", t.path.dense_xy, t.xy, t.s, t.d, panels, titles[sc])
    for name, m in maps.items():
        how = "Scenario I model" if name == "A" else "trained on Route A only"
        plots.costmap_figure(out / f"costmap_route{name}.png", m.mean, m.std, m.extent,
                             data[name].path.dense_xy, f"Route {name} envelope ({how})", threshold)


def _keyframe_examples(file: Path, route: str, taught, repeats, world, col: CollectConfig) -> None:
    """Figs 3.7-3.8: the best and worst keyframes of the zero-offset repeat, landmarks and matches."""
    run = int(np.argmin(np.abs(np.asarray(col.offsets))))
    rep = repeats[run]
    kf_mean = np.array([rep.n_inliers[rep.keyframe == k].mean() if np.any(rep.keyframe == k) else np.nan
                        for k in range(len(taught))])
    teach_scene, teach_seed = run_scene(route, 0, col, world)
    rep_scene, rep_seed = run_scene(route, run + 1, col, world)
    images, kps, matched, titles = [], [], [], []
    for k in (int(np.nanargmax(kf_mean)), int(np.nanargmin(kf_mean))):
        frame = render(teach_scene, col.camera, taught.poses[k], seed=teach_seed * 100003 + k)
        kf = make_keyframe(frame, col.camera, taught.poses[k], taught.s[k], col.localiser, np.random.default_rng(k))
        j = int(np.nonzero(rep.keyframe == k)[0][0])
        live = render(rep_scene, col.camera, rep.poses[j], seed=rep_seed * 100003 + j)
        loc = localise(kf, live.gray, col.camera, col.localiser)
        ok = np.zeros(len(kf.keypoints), bool)
        ok[loc.inliers] = True
        images.append(frame.image)
        kps.append(kf.keypoints[kf.has_landmark])
        matched.append(ok[kf.has_landmark])
        titles.append(f"Route {route} s={taught.s[k]:.1f} m: {kf.has_landmark.sum()} landmarks, "
                      f"{loc.n_inliers} matched")
    plots.keyframes_figure(file, images, kps, matched, titles)


def _tables(results, stats, vocab, n_desc, maps, render_s, cfg) -> dict:
    per = lambda key: {sc: {m: r["scores"][key] for m, r in res.items()} for sc, res in results.items()}  # noqa: E731
    return {
        "f1": per("f1"), "precision": per("precision"), "recall": per("recall"), "rmse": per("rmse"),
        "thesis": THESIS_F1,
        "match_statistics": stats,
        "vocabulary": {"route_C": {"n_words": vocab.size, "n_descriptors": n_desc,
                                   "length_m": ROUTES["C"].length, "tf_idf": cfg.use_idf}},
        "gp": {"target": cfg.target, "kernel": cfg.kernel, "prior_mean": cfg.prior_mean,
               "restarts": cfg.restarts, "max_train": cfg.max_train},
        "hyperparameters": {f"{sc}/{m}": r["hyper"] for sc, res in results.items() for m, r in res.items()},
        "costmap": {f"route_{k}": {"cell_size_m": m.cell_size, "rows": m.shape[0], "cols": m.shape[1],
                                   "origin_x": m.origin[0], "origin_y": m.origin[1],
                                   "mean_of_mean": float(np.nanmean(m.mean)),
                                   "frac_cells_localised": float(np.nanmean(m.mean[np.isfinite(m.mean)] >= cfg.threshold))}
                    for k, m in maps.items()},
        "timing_s": {"collection": {"seconds": round(render_s, 1)}},
    }


if __name__ == "__main__":
    from experiments import results

    main(results.preset_cli(PRESETS, "quick", __doc__))
