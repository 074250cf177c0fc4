"""The settings of the teach-and-repeat envelope study, shared by `experiments.localisation`
(chapter 3) and the envelope part of `experiments.planning`: the rendered park and its runs
(`collect`), the bag-of-words vocabulary, the GP and the cost map. `SETTINGS` holds the three
presets both experiments use; `fit_model` fits one envelope model with them."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import gpenv
from gpenv import envelope
from gpenv.envelope import RouteData
from sims.cache import cache_root
from sims.teach_repeat.collect import CollectConfig
from sims.teach_repeat.localiser import LocaliserConfig
from sims.teach_repeat.renderer import Camera


@dataclasses.dataclass(frozen=True)
class StudyFields:
    """Park, runs, vocabulary, GP and cost-map settings (the CLI flags of both experiments)."""

    cache_dir: Path | None = cache_root() / "teach_repeat"  # renders; None: no cache
    seed: int = 0  # appearance, controller, noise and GP-restart seed
    world_seed: int = 0  # layout and textures of the park
    image_width: int = 640  # pixels
    image_height: int = 480  # pixels
    focal_px: float = 500.0  # pixels (65 degree horizontal field of view at 640)
    n_features: int = 500  # ORB features per image
    keyframe_spacing: float = 0.5  # metres between teach keyframes
    repeat_spacing: float = 1.0  # metres of taught path between repeat frames
    n_far_trees: int = 80  # scattered trees dressing the horizons
    n_words: int = 128  # vocabulary size (k-majority on route C descriptors)
    vocab_iterations: int = 15
    use_idf: bool = False  # tf-idf instead of plain L1-normalised word histograms
    train_offsets: tuple[float, ...] = (-1.0, -0.25, 0.25, 1.0)  # Scenario I training repeats, metres
    threshold: float = 25.0  # matched landmarks for "localised"
    kernel: Literal["matern32", "matern52", "sqexp"] = "matern32"
    prior_mean: Literal["zero", "constant"] = "zero"  # zero: the thesis's zero-mean GP
    target: Literal["sqrt", "count"] = "sqrt"  # GP on sqrt(y) (see target_transform) or on y (thesis)
    restarts: int = 8  # GP hyperparameter restarts
    optimise: bool = True  # maximise the marginal likelihood; False: condition at a data-driven guess
    max_train: int = 500  # training points per GP (a seeded subset beyond this)
    costmap_cell: float = 0.25  # metres
    costmap_max_offset: float = 1.5  # metres either side of the taught path

    def __post_init__(self):
        if self.image_width < 64 or self.image_height < 48:
            raise ValueError(f"--image-width x --image-height must be at least 64 x 48 pixels, got "
                             f"{self.image_width} x {self.image_height}")
        if not self.keyframe_spacing > 0 or not self.repeat_spacing > 0:
            raise ValueError(f"--keyframe-spacing and --repeat-spacing must be > 0 m, got "
                             f"{self.keyframe_spacing}, {self.repeat_spacing}")
        for name, value, low in (("n_words", self.n_words, 2), ("restarts", self.restarts, 1),
                                 ("max_train", self.max_train, 10), ("n_features", self.n_features, 1),
                                 ("vocab_iterations", self.vocab_iterations, 1)):
            if value < low:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {value}")
        for name in ("threshold", "focal_px", "costmap_cell", "costmap_max_offset"):
            if not 0 < getattr(self, name) < float("inf"):
                raise ValueError(f"--{name.replace('_', '-')} must be a finite number > 0, got "
                                 f"{getattr(self, name)}")
        unknown = set(self.train_offsets) - set(CollectConfig().offsets)
        if unknown or not self.train_offsets or len(set(self.train_offsets)) == len(CollectConfig().offsets):
            raise ValueError(f"--train-offsets (train_offsets) must be a proper, non-empty subset of {CollectConfig().offsets}, "
                             f"got {self.train_offsets}")

    @property
    def collect(self) -> CollectConfig:
        camera = Camera(self.image_width, self.image_height, self.focal_px)
        return CollectConfig(world_seed=self.world_seed, seed=self.seed, camera=camera,
                             localiser=LocaliserConfig(n_features=self.n_features),
                             keyframe_spacing=self.keyframe_spacing, repeat_spacing=self.repeat_spacing,
                                                  n_far_trees=self.n_far_trees)


SETTINGS = {
    "smoke": StudyFields(image_width=160, image_height=120, focal_px=125.0, n_features=150,
                         keyframe_spacing=4.0, repeat_spacing=4.0, n_far_trees=10, n_words=16,
                         vocab_iterations=4, restarts=1, optimise=False, costmap_cell=1.0),
    "quick": StudyFields(),
    "paper": StudyFields(repeat_spacing=0.5, n_words=256, restarts=16, max_train=3000),
}


def settings_of(study: StudyFields) -> dict:
    """The study's fields as keyword arguments (for a subclass such as localisation.Config)."""
    return {f.name: getattr(study, f.name) for f in dataclasses.fields(StudyFields)}


def fit_model(model: str, train: RouteData, study: StudyFields) -> gpenv.FittedGP:
    """`gpenv.envelope.fit_envelope` with the study's GP settings."""
    return envelope.fit_envelope(model, train, target=study.target, kernel=study.kernel,
                                 prior_mean=study.prior_mean, optimise=study.optimise,
                                 restarts=study.restarts, seed=study.seed,
                                 max_train=study.max_train)
