"""The project's disk cache folder, shared by the simulators and the CLIs."""
from __future__ import annotations

import os
import pathlib


def cache_root() -> pathlib.Path:
    """PREDICTIVE_SENSING_CACHE, else ~/.cache/predictive-sensing."""
    return pathlib.Path(os.environ.get("PREDICTIVE_SENSING_CACHE",
                                       pathlib.Path.home() / ".cache" / "predictive-sensing"))
