"""A visual teach-and-repeat world seen by a camera (stand-in for the thesis's Oxford park data).

`park.build_park` lays out textured planar surfaces (`world`, `textures`) around routes A, B and C
(`routes`); `renderer.render` draws a pinhole view with OpenCV homography warps and a z-buffer under
a run's `appearance`; `localiser` matches ORB features to a keyframe and counts RANSAC PnP inliers;
`runs` and `collect` record one teach and seven offset repeats per route; `plots` draws them.
"""

from sims.teach_repeat.appearance import Appearance, Scene, prepare_scene, sample_appearance
from sims.teach_repeat.collect import CollectConfig, collect_route, run_scene, vocabulary_descriptors
from sims.teach_repeat.localiser import Keyframe, Localisation, LocaliserConfig, localise, make_keyframe
from sims.teach_repeat.park import build_park, open_lawn
from sims.teach_repeat.renderer import Camera, Frame, render
from sims.teach_repeat.routes import OFFSETS, ROUTES, Controller, Route, RoutePath, sample_route
from sims.teach_repeat.runs import RepeatRun, TeachMap, repeat, teach

__all__ = [
    "OFFSETS", "ROUTES", "Appearance", "Camera", "CollectConfig", "Controller", "Frame", "Keyframe",
    "Localisation", "LocaliserConfig", "RepeatRun", "Route", "RoutePath", "Scene", "TeachMap",
    "build_park", "collect_route", "localise", "make_keyframe", "open_lawn", "prepare_scene", "render",
    "repeat", "run_scene", "sample_appearance", "sample_route", "teach", "vocabulary_descriptors",
]
