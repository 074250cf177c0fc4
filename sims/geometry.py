"""SE(2) poses and grid geometry for the simulators: re-exported from `dtrack.se2` and
`dtrack.grid`, the one implementation that the filter's warp and the recorded-log readers use too.

Frames follow docs/conventions.md: X forward, Y right, yaw positive clockwise seen from above,
and a pose `(x, y, theta)` maps a point `p` of its own frame to `R(theta) p + (x, y)` in the
parent frame. On a grid X points up (decreasing row) and Y right (increasing column).
"""

from __future__ import annotations

from dtrack.grid import GridConfig, cell_centres, points_to_cells
from dtrack.se2 import compose, inverse, relative, rotation, to_local, to_parent, wrap_angle

__all__ = ["GridConfig", "cell_centres", "points_to_cells", "compose", "inverse", "relative",
           "rotation", "to_local", "to_parent", "wrap_angle"]
