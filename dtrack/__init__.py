"""Deep Tracking in JAX: a recurrent ConvGRU filter that turns occluded laser occupancy grids into
unoccluded occupancy now and seconds ahead, and the robot-side path around it.

    import dtrack
    trained = dtrack.load_bundle("results/recorded/quick/bundles/intel_GRU3_VO")
    laser = dtrack.ScanConfig.from_ros(n_beams, angle_min, angle_increment, range_min, range_max)
    tracker = dtrack.StreamingTracker(trained, scan=laser)
    tracker.add_odometry(t, pose); tracker.add_scan(t, ranges)
    now, ahead = tracker.occupancy(), tracker.predict(seconds=3.0)

Modules: `filter` (the filter: build, init_params, step, run, predict), `scan` (scans and point
clouds to grids), `se2` (poses), `grid`, `bundle` (trained trackers on disk), `stream` (the
robot loop), `recording` (recorded logs: CARMEN, ROS bags via `dtrack.rosbag`), `train`,
`baselines`, `metrics`, `semantic`, `ensemble` (K trackers trained and run together) and
`calibration` (reliability of predicted occupancy). `dtrack` never imports the simulators or the experiments.
"""
from dtrack import calibration, ensemble, filter, grid, scan, se2  # noqa: A004 (the module is the filter)
from dtrack.bundle import Bundle, load as load_bundle, save as save_bundle
from dtrack.configs import CONTEXT_NAMES, NAMES, LayerSpec, TrackerConfig, build
from dtrack.filter import init_params, init_state, predict, run, step
from dtrack.grid import GridConfig
from dtrack.recording import Recording, read as read_recording
from dtrack.scan import ScanConfig, rasterise, scan_from_points
from dtrack.stream import StreamingTracker

__all__ = ["calibration", "ensemble", "filter", "grid", "scan", "se2", "Bundle", "load_bundle", "save_bundle",
           "CONTEXT_NAMES", "NAMES", "LayerSpec", "TrackerConfig", "build", "init_params",
           "init_state", "predict", "run", "step", "GridConfig", "Recording", "read_recording",
           "ScanConfig", "rasterise", "scan_from_points", "StreamingTracker"]
