"""The default cell and its configuration: it validates, starts inside every constraint, puts the
tips and shafts where docs/reference/cell.md says; bad configurations are refused with the offending key."""

import copy

import numpy as np
import pytest
import yaml

from orbital_manipulation.bags.samples import bag_parameters
from orbital_manipulation.core.cell import Cell, sphere_point
from orbital_manipulation.core.config import default_config_path
from orbital_manipulation.core.controller import Controller, StartupError
from orbital_manipulation.core.parameters import SHARED, load_shared, recorded_shared
from orbital_manipulation.core.spec import ConfigError, validate

# docs/reference/cell.md, relative to the eye centre c (m)
NEEDLE_TIP = np.array([3.0, -2.0, -7.0]) * 1e-3
LIGHT_GUIDE_TIP = np.array([2.965, -4.159, -1.402]) * 1e-3


@pytest.fixture
def shared():
    return copy.deepcopy(load_shared())


def test_default_config_validates(shared):
    assert default_config_path().is_file()
    assert validate(shared, SHARED) == shared
    assert shared["cell"]["eye"] == {"center": [0.0, 0.0, 0.30], "radius": 0.012}
    assert shared["controller"]["constraints"]["orbital"]["safe_squared_distance"] == pytest.approx(0.0005 ** 2)


def test_default_cell_matches_cell_md(cell):
    assert cell.n == 12 and cell.names == ("needle_arm", "light_guide_arm")
    assert cell.joint_names[0] == "needle_arm_joint1" and cell.joint_names[6] == "light_guide_arm_joint1"
    st = cell.state(cell.q0)
    # tips where docs/reference/cell.md says (the IK that produced the joints was solved to ~5 um: 3-decimal degrees)
    assert np.linalg.norm(st.arms[0].t - NEEDLE_TIP) < 1e-5
    assert np.linalg.norm(st.arms[1].t - LIGHT_GUIDE_TIP) < 1e-5
    for a, P in zip(st.arms, cell.insertion_points):
        assert np.linalg.norm(a.t) < cell.radius
        assert abs(np.linalg.norm(P) - cell.radius) < 1e-15
        assert np.linalg.norm(np.cross(P - a.t, a.l)) < 1e-5     # shaft through the insertion point
        assert np.linalg.norm(a.p - P) < 1e-5                     # ... so the RCM is the insertion point
    assert np.allclose(cell.insertion_points[0], sphere_point(0.012, 45.0, 70.0))
    chord = np.linalg.norm(cell.insertion_points[0] - cell.insertion_points[1])
    assert 0.0155 < chord < 0.0165                                # "about 16 mm"
    # needle tip on the light-guide axis, 6 mm in front of it (C_i, C_t)
    v = st.arms[0].t - st.arms[1].t
    assert np.isclose(np.linalg.norm(v), 0.006, atol=2e-5)
    assert np.degrees(np.arccos(v @ st.arms[1].l / np.linalg.norm(v))) < 0.2
    lo, hi = np.radians(35.0), np.radians(35.0)
    assert np.all(cell.q0 - cell.lower > lo) and np.all(cell.upper - cell.q0 > hi)   # >= 35 deg to the limits


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_startup_check_passes_at_the_default_cell(cell, params, mode):
    ctl = Controller(cell, params, mode=mode)
    st = cell.state(cell.q0)
    for c in ctl.stack:
        assert c.evaluate(st).w >= 0.0, c.name
    ctl.check_start(cell.q0)
    n1, o1 = ctl.registration.planes["C_rot1"]
    for p in (a.p for a in st.arms):   # docs/reference/math.md: RCMs 2.9 mm / 2.5 mm on the positive side of the planes
        assert n1 @ p - o1 > 0.0028
        assert p[2] - cell.radius / 2 > 0.0024


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_startup_refuses_a_configuration_outside_the_safe_set(cell, params, mode):
    ctl = Controller(cell, params, mode=mode)
    arm, sl = cell.arms[1], cell.slices[1]
    near_retina = cell.center + np.array([0.0, -0.004, -0.0113])     # |t2| = 11.99 mm > r - 1 mm
    q2, residual = arm.place_instrument(near_retina, cell.center + cell.insertion_points[1], cell.q0[sl])
    assert residual < 1e-9
    q = cell.q0.copy()
    q[sl] = q2
    with pytest.raises(StartupError) as exc:
        ctl.check_start(q)
    assert exc.value.constraint == "C_r"
    q = cell.q0.copy()
    q[1] -= np.radians(3.0)                        # needle shoulder back: the needle tip leaves the eye
    with pytest.raises(StartupError) as exc:
        ctl.check_start(q)
    assert exc.value.constraint.startswith("C_tr" if mode == "fixed" else "C'_tr")
    assert "outside the eye" in str(exc.value)
    q = cell.q0.copy()
    q[2] = cell.upper[2] + 0.01
    with pytest.raises(StartupError) as exc:
        ctl.check_start(q)
    assert exc.value.constraint == "C_j"


def _raises_key(shared, key, mutate, *, build=False):
    mutate(shared)
    with pytest.raises(ConfigError) as exc:
        cfg = validate(shared, SHARED)
        if build:
            Cell.from_config(cfg["cell"])
    assert exc.value.key == key, str(exc.value)
    assert key in str(exc.value)


def test_missing_key_is_named(shared):
    _raises_key(shared, "controller.constraints.rcm.gain", lambda s: s["controller"]["constraints"]["rcm"].pop("gain"))


def test_unknown_key_is_named(shared):
    _raises_key(shared, "cell.eye.colour", lambda s: s["cell"]["eye"].update(colour="blue"))


def test_wrong_type_is_named(shared):
    _raises_key(shared, "cell.eye.radius", lambda s: s["cell"]["eye"].update(radius="12 mm"))
    _raises_key(copy.deepcopy(load_shared()), "controller.beta", lambda s: s["controller"].update(beta=True))
    _raises_key(copy.deepcopy(load_shared()), "cell.needle_arm.base_xyz",
                lambda s: s["cell"]["needle_arm"].update(base_xyz=[0.0, 0.4]))


def test_an_unknown_qp_backend_is_named(shared):
    _raises_key(shared, "controller.qp.backend", lambda s: s["controller"]["qp"].update(backend="qr"))


def _recording_without(tmp_path, mutate):
    """config/default.yaml as a bag's params.yaml, changed by ``mutate`` (its /** section)."""
    data = yaml.safe_load(default_config_path().read_text())
    mutate(data["/**"]["ros__parameters"])
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(data))
    return tmp_path


def test_a_bag_recorded_before_a_key_existed_reads_with_its_default(tmp_path):
    """A bag's params.yaml from before controller.qp.backend existed: the key takes the default,
    named in a warning; a wrong value in a recording is still refused, naming the key."""
    bag = _recording_without(tmp_path, lambda p: p["controller"]["qp"].pop("backend"))
    shared, filled = recorded_shared(bag / "params.yaml")
    assert filled == ["controller.qp.backend"]
    assert shared["controller"]["qp"]["backend"] == load_shared()["controller"]["qp"]["backend"]
    with pytest.warns(UserWarning, match=r"recorded before these parameters existed.*controller\.qp\.backend"):
        _, params, _ = bag_parameters(bag)
    assert params["qp"]["backend"] == shared["controller"]["qp"]["backend"]
    assert recorded_shared(_recording_without(tmp_path, lambda p: None) / "params.yaml")[1] == []
    bad = _recording_without(tmp_path, lambda p: p["controller"]["qp"].update(max_iter=-3))
    with pytest.raises(ConfigError) as exc:
        recorded_shared(bad / "params.yaml")
    assert exc.value.key == "controller.qp.max_iter"


def test_negative_gain_is_named(shared):
    _raises_key(shared, "controller.constraints.shaft.gain",
                lambda s: s["controller"]["constraints"]["shaft"].update(gain=-1.0))
    _raises_key(copy.deepcopy(load_shared()), "controller.eta", lambda s: s["controller"].update(eta=0.0))


def test_insertion_point_inconsistent_with_initial_joints_is_named(shared):
    _raises_key(shared, "cell.light_guide_arm.insertion_polar_deg",
                lambda s: s["cell"]["light_guide_arm"].update(insertion_polar_deg=35.0), build=True)


def test_tip_outside_the_eye_is_named(shared):
    def pull_out(s):
        q = s["cell"]["needle_arm"]["initial_joints_deg"]
        q[1] -= 3.0                                  # shoulder back: the needle tip leaves the eye
    _raises_key(shared, "cell.needle_arm.initial_joints_deg", pull_out, build=True)


def test_wrong_joint_count_and_limits_are_named(shared):
    _raises_key(shared, "cell.needle_arm.initial_joints_deg",
                lambda s: s["cell"]["needle_arm"]["initial_joints_deg"].pop(), build=True)
    _raises_key(copy.deepcopy(load_shared()), "cell.light_guide_arm.initial_joints_deg",
                lambda s: s["cell"]["light_guide_arm"]["initial_joints_deg"].__setitem__(2, 130.0), build=True)
    _raises_key(copy.deepcopy(load_shared()), "cell.needle_arm.urdf",
                lambda s: s["cell"]["needle_arm"].update(urdf="/nonexistent/arm.urdf"), build=True)
    _raises_key(copy.deepcopy(load_shared()), "cell.needle_arm",
                lambda s: s["cell"]["needle_arm"].update(tip_frame="no_such_frame"), build=True)
