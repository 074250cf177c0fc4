"""Planning with predictions: a space-time cost volume in the robot's current frame from a
tracker's predicted occupancy (and its ensemble spread) and the localisation envelope, searched by
space-time A*, re-planned every step in closed loop.

Modules: `costvolume` (risk grids), `astar` (the planner), `predictors` (current scan, warped
memory, model-free tracker, deep-tracker ensembles, oracle), `closedloop` (episodes and their
scores), `envelope` (localisation-aware paths on a taught route's cost map). `planner` imports
`dtrack` and `gpenv`; neither imports it, nor does it import the simulators.
"""
from planner import astar, closedloop, costvolume, envelope, predictors
from planner.astar import Plan, PlannerConfig, plan
from planner.costvolume import CostVolume, localisation_failure

__all__ = ["astar", "closedloop", "costvolume", "envelope", "predictors", "Plan",
           "PlannerConfig", "plan", "CostVolume", "localisation_failure"]
