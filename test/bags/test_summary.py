"""The one run summary (bags/summary.py) on a stored bag of release 0.1.0, on bags lacking topics
or parameters, and the `report` / `bag info` commands on good and bad paths."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from orbital_manipulation.bags.io import BagWriter
from orbital_manipulation.bags.summary import summarize
from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.ros.interfaces import LATCHED_TOPICS

STORED = Path(__file__).resolve().parents[1] / "data" / "bags" / "composed_orbital_0.1.0"


def _read(bag, topic):
    """(header stamps ns, positions (N, 3)) of a PoseStamped topic, read with rosbags alone."""
    stamps, pos = [], []
    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            pos.append([m.pose.position.x, m.pose.position.y, m.pose.position.z])
    return np.array(stamps, dtype=np.int64), np.array(pos)


def copy_bag(src, dst, drop=(), params=True, shift_ns=0):
    """``src`` without the topics of ``drop`` (and without params.yaml unless ``params``), its
    receive times shifted by ``shift_ns``."""
    w = BagWriter(dst, params_file=Path(src) / "params.yaml" if params else None)
    with AnyReader([Path(src)]) as reader:
        conns = [c for c in reader.connections if c.topic not in drop]
        for c in conns:
            w.add_topic(c.topic, c.msgtype, latched=c.topic in LATCHED_TOPICS)
        for c, t, raw in reader.messages(connections=conns):
            w.write(c.topic, t + shift_ns, raw)
    w.close()
    return Path(dst)


@pytest.fixture(scope="module")
def stored_summary():
    return summarize(STORED)


def test_the_stored_bag_is_small_and_complete():
    assert sum(f.stat().st_size for f in STORED.iterdir()) <= 1.5e6
    assert (STORED / "metadata.yaml").is_file() and (STORED / "params.yaml").is_file()


def test_tracking_error_of_the_stored_bag_matches_an_independent_computation(stored_summary):
    """Each recorded needle tip against the target in force at its stamp (the newest servo_cp
    stamped at or before it), in numpy over the raw poses."""
    tip_t, tips = _read(STORED, "/needle_arm/measured_cp")
    tgt_t, tgts = _read(STORED, "/needle_arm/servo_cp")
    order = np.argsort(tgt_t, kind="stable")
    tgt_t, tgts = tgt_t[order], tgts[order]
    err = []
    for t, p in zip(tip_t, tips):
        k = np.flatnonzero(tgt_t <= t)
        if k.size:
            err.append(1e3 * np.linalg.norm(p - tgts[k[-1]]))
    err = np.array(err)
    assert err.size > 100
    s = stored_summary
    assert s.tracking_mm["tip_source"] == "/needle_arm/measured_cp"
    assert s.tracking_mm["samples"] == err.size
    assert s.tracking_mm["median"] == pytest.approx(float(np.median(err)), rel=1e-12)
    assert s.tracking_mm["max"] == pytest.approx(float(err.max()), rel=1e-12)


def test_the_stored_bag_gives_every_figure(stored_summary):
    s = stored_summary
    assert s.missing == [] and s.errors == [], (s.missing, s.errors)
    assert s.safe and s.safety_ran and s.safety_samples > 500
    assert s.control["source"] == "/controller/servo_jp" and s.control["cycles"] > 500
    assert s.joint_states["source"] == "/controller/measured_js"
    assert 0 < s.control["period_ms"]["median"] < 2.0 and 0 <= s.control["on_time_fraction"] <= 1
    assert s.configured_rate_hz == 1000.0
    assert 0 < s.latency_ms["median"] < 50 and s.latency_ms["samples"] > 50
    assert s.transport_ms["samples"] > 50
    assert s.eye_source == "/eye/measured_cp" and 0 < s.eye_angle_deg[0] <= s.eye_angle_deg[1] < 90
    assert 0 <= s.chord_um["spread_um"] < 50 and s.chord_um["pairs"] > 50
    assert s.modes == ["orbital"]
    text = "\n".join(s.lines())
    for words in ("summary (from the recorded bag)", "control rate", "eye rotation", "tracking error",
                  "device sample -> arm command", "transport to the recorder", "no margin crossed"):
        assert words in text, (words, text)
    d = s.as_dict()
    assert d["tracking_mm"] == s.tracking_mm and d["safe"] is True and d["units"]["latency_ms"] == "ms"
    md = s.markdown()
    assert "| D_OM.lower |" in md and "device sample -> arm command" in md


def test_a_bag_without_some_topics_names_them_and_still_summarises(tmp_path):
    dropped = ("/needle_arm/measured_cp", "/touch/measured_cp", "/diagnostics", "/eye/measured_cp", "/eye/angle",
               "/eye/tilt", "/controller/servo_jp", "/controller/measured_js")
    bag = copy_bag(STORED, tmp_path / "old", drop=dropped)
    s = summarize(bag)
    missing = "; ".join(s.missing)
    for topic in ("/needle_arm/measured_cp", "/touch/measured_cp", "/diagnostics", "/eye/measured_cp"):
        assert topic in missing, missing
    # the figures that remain: the per-arm command stream, the tip by forward kinematics
    assert s.control["source"] == "/needle_arm/servo_jp"
    assert s.tracking_mm["tip_source"] == "joint states (forward kinematics)"
    assert s.tracking_mm["median"] < 1.0
    assert not s.latency_ms and not s.chord_um and s.safety_ran
    assert "not in the bag" in "\n".join(s.lines())


def test_a_bag_without_params_or_commands_never_raises(tmp_path):
    bag = copy_bag(STORED, tmp_path / "bare", params=False,
                   drop=("/controller/servo_jp", "/needle_arm/servo_jp", "/controller/status"))
    s = summarize(bag)
    assert any("params.yaml" in m for m in s.missing), s.missing
    assert not s.safety_ran and s.joint_samples == 0
    assert any("never commanded" in e for e in s.errors) and not s.safe
    assert "\n".join(s.lines()) and s.markdown() and s.as_dict()["missing"] == s.missing
    assert summarize(tmp_path / "nothing_here").errors     # not a bag at all: said, not raised


# ---------------------------------------------------------------- report and bag info: paths
def test_report_on_a_missing_path(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli_main(["report", str(tmp_path / "nope"), "--out", str(out)]) == 2
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) == 1 and "no such file or folder" in printed[0], printed
    assert not out.exists()


def test_report_on_a_folder_that_holds_no_bag(tmp_path, capsys):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    out = tmp_path / "out"
    assert cli_main(["report", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "neither a bag" in capsys.readouterr().out
    assert not out.exists()


def test_report_on_a_folder_of_bags_takes_the_newest(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    shutil.copytree(STORED, runs / "a_old")
    copy_bag(STORED, runs / "b_new", shift_ns=10**9)
    (runs / "not_a_bag").mkdir()
    out = tmp_path / "out"
    assert cli_main(["report", str(runs), "--out", str(out), "--max-samples", "50"]) == 0
    printed = capsys.readouterr().out
    assert "holds 2 bag(s) (a_old, b_new): taking the newest, b_new" in printed, printed
    assert (out / "summary.md").is_file() and (out / "timing.png").is_file()


def test_bag_info_on_the_stored_bag(capsys):
    assert cli_main(["bag", "info", str(STORED)]) == 0
    text = capsys.readouterr().out
    assert "params     params.yaml present" in text
    assert "duration   " in text and "start      " in text and "size       " in text
    with AnyReader([STORED]) as reader:
        counts = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    for topic, (msgtype, n) in counts.items():
        line = next(x for x in text.splitlines() if x.split()[:1] == [topic])
        assert line.split()[1:] == [msgtype, str(n)], line


def test_bag_info_on_bad_paths(tmp_path, capsys):
    assert cli_main(["bag", "info", str(tmp_path / "nope")]) == 2
    assert "no such file or folder" in capsys.readouterr().out
