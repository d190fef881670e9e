"""The paper's studies: the 149 targets, a reduced manipulability run and a reduced
field-of-view run through the real controller, and the microscope model against its analytic cap."""

import csv
import json
import math

import numpy as np
import pytest

from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.microscope import FundusGrid, Microscope, accumulate
from orbital_manipulation.tools.studies import manipulability as man


def test_the_149_targets_are_the_integer_mm_disc_projected_on_the_fundus(cell):
    ij, pts = man.fundus_targets(cell.radius)
    assert len(ij) == len(pts) == 149
    assert len({tuple(p) for p in ij}) == 149
    assert np.all((ij ** 2).sum(axis=1) <= 49)
    # every integer point of the disc is there (brute force over the square)
    full = {(i, j) for i in range(-8, 9) for j in range(-8, 9) if i * i + j * j <= 49}
    assert {tuple(p) for p in ij} == full
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), cell.radius, rtol=0, atol=1e-15)
    assert np.all(pts[:, 2] < 0)                          # the fundus: bottom of the eye
    r = 1e3 * cell.radius
    v = np.column_stack([ij, -np.sqrt(r ** 2 - (ij ** 2).sum(1))])
    np.testing.assert_allclose(pts / cell.radius, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-15)
    # the 14 mm diameter disc: horizontal extent 7 mm projected on the sphere
    assert 1e3 * np.max(np.hypot(pts[:, 0], pts[:, 1])) == pytest.approx(7.0, rel=1e-12)


def test_measures_at_the_start_pose(cell):
    st = cell.state(cell.q0)
    J_without, J_with = man.augmented_jacobians(st)
    assert J_without.shape == (12, 12) and J_with.shape == (7, 12)
    s = np.linalg.svd(J_without, compute_uv=False)
    assert s[-1] / s[0] < 1e-12 and s[-2] / s[0] < 1e-12          # two RCM-on-sphere directions: rank 10
    assert np.linalg.svd(J_with, compute_uv=False)[-1] > 1e-4 * s[0]
    # J'_OM is the derivative of the plain chord |p1 - p2| (finite differences)
    h = 1e-7
    rng = np.random.default_rng(3)
    dq = rng.standard_normal(cell.n)
    chord = lambda q: np.linalg.norm(cell.state(q).arms[0].p - cell.state(q).arms[1].p)  # noqa: E731
    fd = (chord(cell.q0 + h * dq) - chord(cell.q0 - h * dq)) / (2 * h)
    assert man.orbital_jacobian(st) @ dq == pytest.approx(fd, rel=1e-6, abs=1e-12)
    # the fixed-mode null space keeps both RCMs still: J_p N = 0
    N = man.nullspace_basis(man.rcm_constraint_rows(st, "fixed"))
    assert N.shape == (12, 8)
    assert np.abs(np.vstack([st.arms[0].J_p, st.arms[1].J_p]) @ N).max() < 1e-12
    # null(C_R rows) is inside null(J'_OM), so at one configuration w_ns(orbital) >= w_ns(fixed)
    assert man.nullspace_manipulability(st, "orbital") > man.nullspace_manipulability(st, "fixed") > 0


def test_reduced_manipulability_run_through_the_cli(tmp_path):
    out = tmp_path / "m"
    assert cli_main(["study", "manipulability", "--out", str(out), "--targets", "3", "--max-time", "4",
                     "--approach", "step"]) == 0
    with open(out / "manipulability.csv") as f:
        rows = list(csv.DictReader(f))
    for col in ("target_id", "mode", "x_mm", "y_mm", "z_mm", "reached", "tip_error_mm", "eye_angle_deg", "w",
                "w_nullspace", "stop", "binding", "active", "retries"):
        assert col in rows[0], col
    names = set()
    for mode in ("fixed", "orbital"):
        cell, params = load_cell()
        names |= {c.name for c in Controller(cell, params, mode=mode).stack}
    for r in rows:                                  # why every run stopped, and what binds it at the end
        assert r["stop"] in man.STOPS and r["binding"] in names
        assert (r["stop"] == "reached") == (r["reached"] == "True")
    assert len(rows) == 6
    assert sorted(r["mode"] for r in rows) == ["fixed"] * 3 + ["orbital"] * 3
    ids = sorted({int(r["target_id"]) for r in rows})
    assert ids == [0, 74, 148]
    _, pts = man.fundus_targets(0.012)
    for r in rows:
        p = pts[int(r["target_id"])]
        assert [float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])] == pytest.approx(list(1e3 * p), abs=1e-6)
        assert float(r["w_nullspace"]) > 0
        if r["mode"] == "fixed":
            assert float(r["sigma_min_rel"]) < 1e-12          # J_without singular to numerical precision
            assert float(r["w"]) < 1e-30
            assert float(r["eye_angle_deg"]) == 0.0
        else:
            assert float(r["sigma_min_rel"]) > 1e-4
            assert float(r["w"]) > 1e-7
            assert float(r["eye_angle_deg"]) > 1.0             # orbital manipulation turned the eye
    # 4 s of simulated time brings every orbital positioning close (from 6-10 mm away; the last part
    # runs along the eye wall C_w, which closes at most exponentially);
    # the centre target is reached (<= 0.1 mm) in both modes
    orbital = [r for r in rows if r["mode"] == "orbital"]
    assert all(float(r["tip_error_mm"]) < 0.5 for r in orbital), orbital
    centre = [r for r in rows if r["target_id"] == "74"]
    assert all(r["reached"] == "True" and float(r["tip_error_mm"]) <= 0.1 for r in centre), centre
    summary = json.loads((out / "manipulability.json").read_text())
    assert summary["modes"]["orbital"]["reached"] == sum(r["reached"] == "True" for r in orbital)
    assert summary["modes"]["fixed"]["w"]["max"] < 1e-30 < summary["modes"]["orbital"]["w"]["min"]
    assert (out / "manipulability.png").stat().st_size > 20000


def test_static_visible_region_is_the_analytic_cap(cell):
    m = Microscope.from_cell(cell)
    a, r, al = cell.pupil_radius, cell.radius, cell.view_half_angle
    assert m.static_cap_angle == pytest.approx(2 * al + math.asin(a / r), rel=1e-12)
    # just inside / outside the analytic boundary, all around
    phi = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    for dth, expect in ((-1e-3, True), (1e-3, False)):
        th = m.static_cap_angle + dth
        x = r * np.column_stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), -np.cos(th) * np.ones_like(phi)])
        assert np.all(m.visible(x, np.array([0.0, 0.0, 1.0])) == expect)
    grid = FundusGrid(r, 0.1e-3)
    seen = accumulate(m, grid, [np.array([0.0, 0.0, 1.0])])
    assert grid.area(seen) == pytest.approx(m.static_cap_area, rel=5e-3)
    # a tilted microscope direction sees a region centred away from the pole
    u = np.array([math.sin(0.2), 0.0, math.cos(0.2)])
    tilted = accumulate(m, grid, [u])
    assert np.mean(grid.points[tilted, 0]) < -1e-3 and np.any(tilted & ~seen)


def test_reduced_fov_run(cell, tmp_path):
    out = tmp_path / "f"
    assert cli_main(["study", "fov", "--out", str(out), "--raster-half-mm", "1.5", "--line-spacing-mm", "3",
                     "--speed-mm-s", "8", "--grid-mm", "0.2"]) == 0
    res = json.loads((out / "fov.json").read_text())
    m = Microscope.from_cell(cell)
    assert res["area_mm2"]["fixed"] == pytest.approx(1e6 * m.static_cap_area, rel=1e-2)
    assert res["area_mm2"]["orbital"] > 1.05 * res["area_mm2"]["fixed"]
    assert res["ratio"] == pytest.approx(res["area_mm2"]["orbital"] / res["area_mm2"]["fixed"])
    assert res["max_eye_angle_deg"]["fixed"] == 0.0 and res["max_eye_angle_deg"]["orbital"] > 1.0
    assert set(res["worst_margin"]) >= {"C_R.needle_arm", "D_OM.lower", "C_s"}
    assert not res["seen_touches_grid_edge"]["orbital"]
    assert (out / "fov.png").stat().st_size > 20000
