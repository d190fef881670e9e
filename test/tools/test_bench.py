"""`orbital_manipulation bench --quick --no-graph --json`: the documented keys with sane values.

No timing assertions (timings depend on the machine and its load): only that every figure the
README documents is there, finite and consistent with the others.
"""

import json
import math

from orbital_manipulation import cli

STACKS = ("fixed_full", "orbital_full", "orbital_minimal", "orbital_full_measured")


def test_bench_quick_json_has_the_documented_keys(tmp_path):
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "--quick", "--no-graph", "--no-scaling", "--steps", "300", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    rows = {}
    for stack in STACKS:
        s = data["control_step_us"][stack]
        for key in ("median", "p90", "p99", "max"):
            assert math.isfinite(s[key]) and s[key] > 0, (stack, key, s[key])
        assert s["median"] <= s["p90"] <= s["p99"] <= s["max"]
        assert 0 < s["cpu"]["median"] <= s["cpu"]["max"]
        assert s["variables"] == 12
        assert s["steps"] == 300
        assert s["failures"] == 0, s["failure_status"]
        rows[stack] = s["rows"]
        f = data["floor_us"][stack]
        assert 0 < f["kinematics"] and 0 < f["qp_update"] and 0 < f["qp_solve"]
        assert math.isclose(f["total"], f["kinematics"] + f["qp_update"] + f["qp_solve"])
        b = data["breakdown"][stack]
        assert set(b) == {"kinematics", "constraints", "qp_setup", "qp_solve", "other"}
        assert all(v >= 0 for v in b.values())
        assert math.isfinite(data["overhead_ratio"][stack])
    # minimal orbital stack = D_OM band (2 rows) + C'_tr of both tips (2 rows)
    assert rows["orbital_minimal"] == 4
    assert rows["orbital_full"] > rows["orbital_minimal"]
    assert rows["fixed_full"] > 4
    assert rows["orbital_full_measured"] == rows["orbital_full"]
    # first use of the compiled kernels: compiling (empty cache) takes longer than loading the cache
    assert 0 < data["compile_cached_s"] < data["compile_s"]
    assert data["graph"] == {}
    assert data["machine"]["cores"] >= 1



def test_machine_floor_measures_a_bare_loop_with_the_graph_figures():
    """The bench's reference for the graph figures: a bare loop of the same period on the host's
    loop CPUs and priority (no timing assertion: only that the figures are there and consistent)."""
    from orbital_manipulation.tools.bench.machine import machine_floor

    f = machine_floor(1000.0, 1.0)
    assert f["cycles"] > 100
    assert 0.0 <= f["on_time_fraction"] <= 1.0
    pm = f["period_ms"]
    assert 0 < pm["median"] <= pm["p99"] <= pm["p999"] <= pm["max"]
    assert 0 < f["achieved_rate_hz"] <= 1100.0
    assert f["steal_ms"] is None or f["steal_ms"] >= 0
