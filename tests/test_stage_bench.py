"""``instar-dask bench --pipeline``: a pipeline block timed stage by stage (no timing asserted)."""

import math

import pytest

from tests.conftest import write_smoke_config


@pytest.fixture(scope="module")
def smoke_config(tmp_path_factory, synth_flight_path):
    from instar_dask.config import load_config

    tmp = tmp_path_factory.mktemp("stage_bench")
    on, _ = write_smoke_config(tmp, synth_flight_path, name="with_atm")
    off, _ = write_smoke_config(tmp, synth_flight_path, name="no_atm", extra="[atmosphere]\nenabled = false\n")
    return load_config(on), load_config(off)


def test_stage_bench_reports_each_stage_of_the_pipelines_block(smoke_config):
    from instar_dask.pipeline import Plan, ensure_flight
    from instar_dask.rounds import worker_context
    from instar_dask.stage_bench import format_stage_bench, run_stage_bench

    lc, lc_off = smoke_config
    d = run_stage_bench(lc, cases=16, repeats=1, cores=2)
    prep, steps, _ = worker_context(Plan(lc, ensure_flight(lc)).inputs)
    assert d["nodes"] == prep.nodes["node_step"].size and d["outputs"] == len(steps)
    assert d["atmosphere_window_s"][0] < d["atmosphere_window_s"][1]
    assert set(d["block_s"]) == {"score", "profiles", "atmosphere"}
    for k, v in d["block_s"].items():  # per case and per 1,000 cases on 2 cores: the same time
        assert v > 0 and math.isclose(d["ms_per_case"][k] * 1e-3 * 1000 / 2, d["s_per_1000_cases_all_cores"][k])
    s = d["s_per_1000_cases_all_cores"]
    assert math.isclose(d["atmosphere_extra_s_per_1000"], s["atmosphere"] - s["profiles"])
    text = format_stage_bench(d)
    assert "with_atm" in text and "+ atmosphere" in text
    d_off = run_stage_bench(lc_off, cases=16, repeats=1)
    assert "atmosphere_extra_s_per_1000" not in d_off and d_off["atmosphere_window_s"] is None
    assert "off in this pipeline" in format_stage_bench(d_off)


def test_stage_bench_rejects_an_empty_block(smoke_config):
    from instar_dask.stage_bench import run_stage_bench

    with pytest.raises(ValueError, match="cases and repeats must be >= 1"):
        run_stage_bench(smoke_config[0], cases=0)
