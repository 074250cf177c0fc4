"""The paper presets at full shape (slow: minutes on CPU): each experiment's largest training
step compiles and takes two optimiser steps, with and without rematerialisation."""
import math

import pytest

from experiments import benchmark_tracking as bt


@pytest.mark.slow
@pytest.mark.parametrize("experiment", sorted(bt.PAPER_MODELS))
def test_paper_preset_trains_two_steps_and_remat_cuts_its_memory(experiment):
    tcfg, batch, frames = bt.paper_shape(experiment)
    plain, remat = bt.paper_memory_row(experiment, False), bt.paper_memory_row(experiment, True)
    for row in (plain, remat):
        assert (row["batch_size"], row["seq_len"]) == (batch, frames)
        assert row["grid"] == list(tcfg.grid_shape)
        assert all(math.isfinite(v) for v in row["losses"])
        assert row["losses"][1] < row["losses"][0]  # the first Adam step lowers the loss
        assert row["peak_rss_mb"] > row["rss_before_compile_mb"] > 0
    assert remat["losses"][0] == pytest.approx(plain["losses"][0], rel=1e-6)
    assert remat["xla_temp_mb"] < plain["xla_temp_mb"]
