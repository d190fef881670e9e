"""Scripted device patterns: start at home, stay horizontal, cover the fundus workspace after scaling."""

import numpy as np
import pytest

from orbital_manipulation.core.config import default_config_path, node_parameters, read_parameter_file
from orbital_manipulation.core.parameters import NODE_SCHEMAS, validate_node
from orbital_manipulation.devices.haptic import HapticBridge, HapticParams
from orbital_manipulation.devices.patterns import (
    Circle,
    ClutchSchedule,
    CsvPlayback,
    PatternError,
    Raster,
    make_pattern,
)


@pytest.fixture
def touch_params():
    data = read_parameter_file(default_config_path())
    return validate_node(node_parameters(data, "touch_device"), NODE_SCHEMAS["touch_device"])


def sample(pattern, duration, dt=0.005):
    t = np.arange(0.0, duration, dt)
    return t, np.array([pattern.position(x) for x in t])


def test_circle_starts_at_home_and_is_horizontal():
    home = np.array([0.01, -0.02, 0.05])
    c = Circle(home, 0.03, 8.0)
    t, p = sample(c, 8.0)
    assert np.allclose(p[0], home)
    assert np.allclose(p[:, 2], home[2])
    assert np.allclose(np.linalg.norm(p[:, :2] - c.center[:2], axis=1), 0.03)
    assert np.allclose(c.position(8.0), home)                       # periodic
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.005
    assert np.allclose(speed, 2 * np.pi * 0.03 / 8.0, rtol=1e-3)


def test_raster_covers_the_rectangle_parallel_to_the_image_plane():
    home = np.zeros(3)
    r = Raster(home, 0.06, 0.06, 0.01, 0.02, (-0.03, 0.0, 0.0))
    t, p = sample(r, r.period, dt=0.01)
    assert np.allclose(p[0], home) and np.allclose(r.position(r.period), home, atol=1e-9)
    assert np.allclose(p[:, 2], 0.0)
    assert np.isclose(p[:, 0].min(), -0.06, atol=1e-3) and np.isclose(p[:, 0].max(), 0.0, atol=1e-3)
    assert np.isclose(p[:, 1].min(), -0.03, atol=1e-3) and np.isclose(p[:, 1].max(), 0.03, atol=1e-3)
    # every 10 mm line is visited: 7 lines from -30 mm to +30 mm
    ys = np.round(r.points[1:-1, 1], 6)
    assert sorted(set(ys)) == pytest.approx(np.linspace(-0.03, 0.03, 7))
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.01
    assert np.all(speed <= 0.02 * (1 + 1e-6))


def test_clutch_schedule():
    s = ClutchSchedule([0.5, 2.0, 3.0, 4.0])
    assert [s(t) for t in (0.0, 0.5, 1.9, 2.0, 2.5, 3.0, 4.0)] == [False, True, True, False, False, True, False]
    with pytest.raises(PatternError, match="clutch_schedule"):
        ClutchSchedule([1.0])
    with pytest.raises(PatternError, match="increase"):
        ClutchSchedule([1.0, 0.5])


def test_csv_playback_interpolates_loops_and_reads_the_clutch(tmp_path):
    f = tmp_path / "poses.csv"
    f.write_text("t,x,y,z,qx,qy,qz,qw,clutch\n0,0,0,0,0,0,0,1,0\n1,0.01,0,0,0,0,0,1,1\n2,0.01,0.02,0,0,0,0,1,1\n")
    p = CsvPlayback(f, loop=True)
    assert np.allclose(p.position(0.5), [0.005, 0, 0])
    assert np.allclose(p.position(1.5), [0.01, 0.01, 0])
    assert np.allclose(p.position(2.5), [0.005, 0, 0])              # looped (period 2 s)
    assert not p.clutch(0.5) and p.clutch(1.2)
    pos, q = p.pose(1.5)
    assert np.allclose(q, [0, 0, 0, 1])
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y\n0,0,0\n")
    with pytest.raises(PatternError, match="missing columns"):
        CsvPlayback(bad)
    bad.write_text("t,x,y,z\n0,0,0,0\n0,1,0,0\n")
    with pytest.raises(PatternError, match="increase"):
        CsvPlayback(bad)
    with pytest.raises(PatternError, match="csv.file"):
        CsvPlayback(tmp_path / "missing.csv")


def test_make_pattern_from_the_default_parameters(touch_params, tmp_path):
    assert isinstance(make_pattern("circle", touch_params), Circle)
    assert isinstance(make_pattern("raster", touch_params), Raster)
    with pytest.raises(PatternError, match="csv.file"):
        make_pattern("csv", touch_params)
    f = tmp_path / "p.csv"
    f.write_text("t,x,y,z\n0,0,0,0\n1,0.01,0,0\n")
    touch_params["csv"]["file"] = str(f)
    assert isinstance(make_pattern("csv", touch_params), CsvPlayback)
    touch_params["raster"]["spacing"] = 1.0
    with pytest.raises(PatternError, match="raster.spacing"):
        make_pattern("raster", touch_params)


@pytest.mark.parametrize("name", ["circle", "raster"])
def test_default_patterns_through_the_bridge_move_the_needle_a_few_mm_horizontally(name, touch_params, cell):
    """Through the default bridge (scale 0.1): needle targets stay horizontal, inside the eye and the
    clamp ball, and cover a workspace of a few mm (the fundus area the microscope sees)."""
    data = read_parameter_file(default_config_path())
    hp = validate_node(node_parameters(data, "haptic_bridge"), NODE_SCHEMAS["haptic_bridge"])
    bridge = HapticBridge(HapticParams.from_config(hp, cell.center, cell.radius))
    tip0 = cell.tips(cell.q0)[0][0]
    bridge.set_tip(tip0)
    pattern = make_pattern(name, touch_params)
    period = pattern.period
    targets = []
    for t in np.arange(0.0, period, 0.005):
        bridge.set_buttons([int(pattern.clutch(t))], t)
        out = bridge.device(pattern.position(t), t)
        targets.append(out.target)
        bridge.set_tip(out.target)                   # an ideal needle
    x = np.array(targets)
    assert np.allclose(x[:, 2], tip0[2], atol=1e-9)                     # parallel to the image plane
    extent = x.max(axis=0) - x.min(axis=0)
    assert 0.004 <= extent[0] <= 0.008 and 0.004 <= extent[1] <= 0.008  # a few mm each way
    assert np.all(np.linalg.norm(x - cell.center, axis=1) <= cell.radius - hp["clamp_margin"] + 1e-12)


@pytest.mark.parametrize("body, where, what", [
    ("0,0,0,0\n0.1,0,0\n", "line 3, column 4 (z)", "empty"),                  # a short row (the NoneType leak)
    ("0,0,0,0\n0.1,0,abc,0\n", "line 3, column 3 (y)", "not a number: 'abc'"),
    ("0,0,0,0\n0.1,0,0,nan\n", "line 3, column 4 (z)", "must be finite"),
    ("0,0,0,0\n0.1,0,0,0\n0.1,0,0,0\n", "line 4, column 1 (t)", "must increase strictly"),
    ("0,0,0,0\n0.1,0,0,0,7\n", "line 3", "5 fields, the header names 4"),
])
def test_csv_errors_name_the_file_line_and_column(tmp_path, body, where, what):
    f = tmp_path / "poses.csv"
    f.write_text("t,x,y,z\n" + body)
    with pytest.raises(PatternError) as info:
        CsvPlayback(f)
    text = str(info.value)
    assert f"{f}, {where}" in text and what in text, text
    assert "NoneType" not in text and "float()" not in text, text
