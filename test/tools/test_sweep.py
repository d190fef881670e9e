"""`campaign --bags ... --grid ...`: every bag replayed under every grid point on Dask, the same rows on
1 or 2 workers and on an existing scheduler; a bad grid key or value exits 2 naming it."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.tools import sweep

BAND = "controller.constraints.orbital.safe_squared_distance"


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    for seed in (3, 5):
        assert cli_main(["simulate", "--seed", str(seed), "--mode", "orbital", "--duration", "0.3",
                         "--bag", str(root / f"s{seed}")]) == 0
    return root


def _rows(out):
    with open(Path(out) / sweep.TABLE) as f:
        return [{k: v for k, v in r.items() if k not in sweep.NONDETERMINISTIC} for r in csv.DictReader(f)]


def test_same_rows_on_1_and_2_workers_and_an_existing_scheduler(bags, tmp_path):
    from dask.distributed import LocalCluster

    args = ["campaign", "--bags", str(bags), "--grid", f"{BAND}=0.2e-7,2.5e-7"]
    assert cli_main([*args, "--out", str(tmp_path / "w1"), "--workers", "1"]) == 0
    assert cli_main([*args, "--out", str(tmp_path / "w2"), "--workers", "2"]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as existing:
        assert cli_main([*args, "--out", str(tmp_path / "ext"), "--scheduler", existing.scheduler_address]) == 0
    one, two, ext = (_rows(tmp_path / d) for d in ("w1", "w2", "ext"))
    assert one == two == ext                # every figure to the last bit (repr round-trips)
    assert [(Path(r["bag"]).name, r["kind"]) for r in one] == [("s3", "recorded"), ("s3", "replayed"),
                                                               ("s3", "replayed"), ("s5", "recorded"),
                                                               ("s5", "replayed"), ("s5", "replayed")]
    assert all(r["error"] == "" for r in one)
    narrow = [r for r in one if r.get(BAND) == repr(2e-8)]
    assert narrow and all(float(r["D_OM_deviation_mm2.min"]) >= -0.02 - 1e-4 for r in narrow)
    summary = (tmp_path / "w1" / "summary.md").read_text()
    assert "| recorded | 2 |" in summary and f"| {BAND}=2e-08 | 2 |" in summary
    assert (tmp_path / "w1" / "plots" / "D_OM_deviation_mm2.min.png").is_file()


@pytest.mark.parametrize("grid, message", [
    (BAND.replace("squared", "sqared") + "=1e-7", f"did you mean '{BAND}'"),
    ("controller.betta=0.1,0.2", "did you mean 'controller.beta'"),
    ("controller.beta=0.1,2", "bad value '2' of 'controller.beta'"),
    ("mode=orbital,fixd", "bad value 'fixd' of 'mode'"),
    ("controller.beta", "expected KEY=V1,V2"),
])
def test_a_bad_grid_key_or_value_exits_2_naming_it(bags, tmp_path, capsys, grid, message):
    assert cli_main(["campaign", "--bags", str(bags), "--grid", grid, "--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err


def test_grid_points_and_overrides():
    grid = sweep.parse_grid(["mode=orbital,fixed", "haptic_bridge.force.onset=0.001,0.002", f"{BAND}=1e-7"])
    pts = sweep.points(grid)
    assert len(pts) == 4 and pts[0] == (("mode", "orbital"), ("haptic_bridge.force.onset", 0.001), (BAND, 1e-7))
    data, mode = sweep.overrides(pts[0])
    assert mode == "orbital"
    assert data == {"/**/haptic_bridge": {"ros__parameters": {"force": {"onset": 0.001}}},
                    "/**": {"ros__parameters": {"controller": {"constraints": {"orbital": {
                        "safe_squared_distance": 1e-7}}}}}}


def test_sessions_or_bags_is_required(tmp_path, capsys):
    assert cli_main(["campaign", "--out", str(tmp_path / "o")]) == 2
    assert "--sessions N is required" in capsys.readouterr().err
    assert cli_main(["campaign", "--bags", str(tmp_path), "--grid", "mode=fixed", "--out", str(tmp_path / "o")]) == 2
    assert "no bag there" in capsys.readouterr().err
