"""Fixtures shared by the test modules."""
import pytest


@pytest.fixture(scope="session")
def smoke_ckpt_root(tmp_path_factory):
    """One checkpoint root for every experiment smoke run of the session.

    The semantics smoke run reads the static_intersection and moving_sensor smoke trackers
    (GRU3DilConvBias_16, Dataset 2 GRU3_VO); with one root, whichever smoke run comes second
    restores them instead of training them again. Checkpoints are keyed by their run settings
    (dtrack.train refuses a mismatched one), so sharing changes no result."""
    return tmp_path_factory.mktemp("smoke_ckpt")
