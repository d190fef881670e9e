"""`orbital_manipulation replay`: a recorded session's operator input through another configuration.

A seeded campaign session bag (``simulate --seed``: device samples, clutch, a registration) is
the recording: fast and deterministic. The replayed bag is a graph bag (check_bag and report
read it), bad input exits 2 in one line, a crossed constraint exits 1 with the bag kept.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from orbital_manipulation.bags import io as B
from orbital_manipulation.bags import samples as S
from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.ros.interfaces import CONTRACT_TOPICS
from orbital_manipulation.tools import replay as R


@pytest.fixture(scope="module")
def session_bag(tmp_path_factory):
    """Seed 3 in orbital mode, 0.6 s: clutch released and engaged again, device samples at 200 Hz."""
    path = tmp_path_factory.mktemp("rec") / "s3"
    assert cli_main(["simulate", "--seed", "3", "--mode", "orbital", "--duration", "0.6", "--bag", str(path)]) == 0
    return path


def _bag_with(path: Path, topics: tuple, cell) -> Path:
    """A minimal bag of the session's parameters holding only ``topics`` (joint states, registration)."""
    from orbital_manipulation.tools.sim_bag import _Msgs, session_parameter_text

    m = _Msgs()
    w = B.BagWriter(path, params_text=session_parameter_text(None, "orbital", "damp"))
    names = [list(cell.joint_names[s]) for s in cell.slices]
    t0 = 1_000_000_000
    for k in range(20):
        ns = t0 + k * 1_000_000
        for i, arm in enumerate(cell.names):
            topic = f"/{arm}/measured_js"
            if topic not in w:
                w.add_topic(topic, CONTRACT_TOPICS[topic])
            w.write(topic, ns, m.cdr(m.joint_state(ns, names[i], cell.q0[cell.slices[i]], np.zeros(6))))
        if "/controller/registration" in topics and k == 0:
            w.add_topic("/controller/registration", CONTRACT_TOPICS["/controller/registration"], latched=True)
            w.write("/controller/registration", ns, m.cdr(m.joint_state(ns, cell.joint_names, cell.q0,
                                                                          np.zeros(cell.n), frame="orbital")))
    w.close()
    return path


def _errors(capsys) -> str:
    """stderr without the warning that this test process loaded another ProxSuite build first."""
    return "\n".join(line for line in capsys.readouterr().err.splitlines() if "warning" not in line)


def test_replay_writes_a_graph_bag_that_check_bag_and_report_read(session_bag, tmp_path, capsys):
    from orbital_manipulation.tools.report import make_report

    out = tmp_path / "out"
    assert cli_main(["replay", str(session_bag), "--out", str(out)]) == 0
    bag = out / R.REPLAY_NAME
    topics = B.bag_topics(bag)
    for t in ("/controller/registration", "/touch/measured_cp", "/touch/buttons", "/needle_arm/servo_cp",
              "/controller/margins", "/needle_arm/servo_jp"):
        assert t in topics, t
    assert S.check_bag(bag).ok
    s = make_report(bag, tmp_path / "report")
    assert s["modes"] == ["orbital"] and s["duration_s"] == pytest.approx(0.6, abs=2e-3)
    assert "x real time" in capsys.readouterr().out
    # the same clock as the recording: the replay starts at the bag's registration stamp
    rec = R.read_recording(session_bag)
    assert S.read_joint_samples(bag).stamps[0] == rec.start_ns


def test_a_replay_never_writes_into_the_input_bag_nor_over_a_replay(session_bag, tmp_path, capsys):
    assert cli_main(["replay", str(session_bag), "--out", str(session_bag / "x")]) == 2
    assert "inside the input bag" in capsys.readouterr().err
    assert not (session_bag / "x").exists()
    out = tmp_path / "o"
    (out / R.REPLAY_NAME).mkdir(parents=True)
    assert cli_main(["replay", str(session_bag), "--out", str(out)]) == 2
    assert "never overwritten" in capsys.readouterr().err


def test_bad_input_exits_2_in_one_line(tmp_path, capsys, cell):
    no_input = _bag_with(tmp_path / "no_input", ("/controller/registration",), cell)
    assert cli_main(["replay", str(no_input), "--out", str(tmp_path / "a")]) == 2
    err = _errors(capsys)
    assert "no usable operator input" in err and len(err.splitlines()) == 1
    old = _bag_with(tmp_path / "old", (), cell)
    assert cli_main(["replay", str(old), "--out", str(tmp_path / "b")]) == 2
    err = _errors(capsys)
    assert "unknown layout" in err and "/controller/registration" in err and len(err.splitlines()) == 1
    assert cli_main(["replay", str(tmp_path / "missing"), "--out", str(tmp_path / "c")]) == 2
    assert "not a rosbag2 bag folder" in capsys.readouterr().err


def test_bad_config_key_exits_2_naming_it(session_bag, tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("/**:\n  ros__parameters:\n    controller:\n      betta: 0.5\n")
    assert cli_main(["replay", str(session_bag), "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "controller.betta" in err and "did you mean 'controller.beta'" in err


def test_a_crossed_constraint_exits_1_and_keeps_the_bag(session_bag, tmp_path, monkeypatch):
    class Crossed:
        ok = False
        violations = [object()]

    monkeypatch.setattr(S, "check_bag", lambda path, **kw: Crossed())
    out = tmp_path / "o"
    assert cli_main(["replay", str(session_bag), "--out", str(out)]) == 1
    assert (out / R.REPLAY_NAME / "metadata.yaml").is_file()


def test_servo_cp_is_the_input_without_device_topics(tmp_path):
    """A bag without /touch/*: the recorded needle targets drive the replay."""
    rec_bag = tmp_path / "circle"
    assert cli_main(["simulate", "--duration", "0.3", "--bag", str(rec_bag)]) == 0
    rec = R.read_recording(rec_bag)
    assert rec.input_kind == "servo_cp" and len(rec.input_stamps) == 30
    res = R.replay(rec_bag, tmp_path / "o", rec=rec)
    assert res.safety.ok and res.run.held_steps == 0
    params = json.loads(json.dumps(res.params))     # plain values
    assert params["mode"] == "orbital"


def _config(tmp_path, name: str, controller: dict) -> Path:
    import yaml

    path = tmp_path / name
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"controller": controller}}}))
    return path


def test_comparison_names_every_figure_and_what_is_not_reproduced(session_bag, tmp_path, capsys):
    """A narrower D_OM band: the replayed column shows it (D_OM - D_OM,init reaches -0.04 mm^2 here)."""
    out = tmp_path / "o"
    band = _config(tmp_path, "band.yaml", {"constraints": {"orbital": {"safe_squared_distance": 0.2e-7}}})
    assert cli_main(["replay", str(session_bag), "--config", str(band), "--out", str(out)]) == 0
    text = (out / "comparison.md").read_text()
    for figure in ("tracking_error_mm.median", "worst_margin.C_t", "near_boundary_s.C_t", "held_status",
                   "eye_angle_max_deg", "eye_tilt_max_deg", "fundus_area_mm2", "force_max_N", "step_time_us.median",
                   "What the replay does not reproduce", "live timing jitter", "dropped or late device samples"):
        assert figure in text, figure
    assert (out / "comparison_tracking.png").is_file() and (out / "comparison_margins.png").is_file()
    comp = json.loads((out / "comparison.json").read_text())
    rec, rep = comp["recorded"], comp["replayed"]
    # the D_OM excursion follows the band: within +-D_safe = 0.02 mm^2 in the replay, beyond it recorded
    assert rec["D_OM_deviation_mm2.min"] < -0.03
    assert -0.02 - 1e-4 <= rep["D_OM_deviation_mm2.min"] < -0.019
    assert rep["worst_margin.D_OM.lower"] < 1e-7 < rec["worst_margin.D_OM.lower"]
    assert "replayed" in capsys.readouterr().out


# ---------------------------------------------------------------- fidelity of the replay itself
#: self-replay bound on a session bag (the recording and the replay run the same core at the same T):
#: measured 5e-13 mm / 8e-12 deg with the portable ProxSuite build, up to ~1e-9 with another; the
#: bound leaves room for round-off and fails for a wrong mode or T (deviations of 0.1 mm and more)
SELF_REPLAY_TIP_MM = 1e-3
SELF_REPLAY_EYE_DEG = 1e-3


def _deviation(bag, res):
    from orbital_manipulation.tools import replay_compare as RC

    rec, rep = {}, {}
    RC.figures(bag, rec)
    RC.figures(res.bag, rep)
    return RC.deviation(rec, rep)


def test_self_replay_reproduces_the_recording(session_bag, tmp_path):
    res = R.replay(session_bag, tmp_path / "self")
    dev = _deviation(session_bag, res)
    assert dev["needle_tip_rms_mm"] < SELF_REPLAY_TIP_MM and dev["needle_tip_max_mm"] < SELF_REPLAY_TIP_MM, dev
    assert dev["eye_angle_max_deg"] < SELF_REPLAY_EYE_DEG, dev
    rec = S.read_joint_samples(session_bag)
    rep = S.read_joint_samples(res.bag)
    assert np.array_equal(rec.stamps, rep.stamps) and np.abs(rec.q - rep.q).max() < 1e-9
    # the same holds: both hold on the same steps (none here) and register in the same mode
    assert res.run.held_steps == 0 and res.run.registrations == [(0, "orbital")]


@pytest.mark.parametrize("change", ["mode", "period"])
def test_the_fidelity_bound_fails_for_a_wrong_mode_or_period(session_bag, tmp_path, change):
    """The bound is a real one: the replay in fixed mode, or at T = 2 ms, leaves it."""
    if change == "mode":
        res = R.replay(session_bag, tmp_path / "fixed", mode="fixed")
    else:
        res = R.replay(session_bag, tmp_path / "T", config=_config(tmp_path, "T.yaml", {"rate_hz": 500.0}))
        assert res.run.period == pytest.approx(2e-3)
    dev = _deviation(session_bag, res)
    off = dev["needle_tip_max_mm"] > 10 * SELF_REPLAY_TIP_MM or dev["eye_angle_max_deg"] > 10 * SELF_REPLAY_EYE_DEG
    assert off, dev
