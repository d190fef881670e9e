"""Safety campaigns on a real Dask cluster: reproducible per seed whatever the
scheduler and the number of workers, an injected violation found, reported and replayed into a
bag the independent check and `report` read, an interrupted campaign resumed, CLI values checked."""

from __future__ import annotations

import csv
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from orbital_manipulation.bags.samples import check_bag
from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.core.config import default_config_path
from orbital_manipulation.devices import sessions
from orbital_manipulation.tools import campaign

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _rows(out):
    with open(Path(out) / campaign.TABLE) as f:
        return list(csv.DictReader(f))


def _by_session(rows):
    """(seed, mode) -> the row without the columns that are not a function of the session."""
    return {(r["seed"], r["mode"]): {k: v for k, v in r.items() if k not in campaign.NONDETERMINISTIC} for r in rows}


def leaky_config(path: Path) -> Path:
    """The default parameters with the step check off at T = 4 ms: the VFIs leak at second order."""
    data = yaml.safe_load(Path(default_config_path()).read_text())
    ctl = data["/**"]["ros__parameters"]["controller"]
    ctl["step_check"], ctl["rate_hz"] = False, 250.0
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# ------------------------------------------------------------------ the generator
def test_a_seed_is_one_session():
    a, b = sessions.random_session(5, "fixed", 2.0), sessions.random_session(5, "fixed", 2.0)
    assert a == b
    other = sessions.random_session(5, "orbital", 2.0)      # the mode changes nothing else
    assert (other.segments, other.switch_at, other.light_guide_task) == (a.segments, a.switch_at, a.light_guide_task)
    drawn = [sessions.random_session(s, None, 2.0) for s in range(40)]
    assert len({d.segments for d in drawn}) == 40
    kinds = {seg.kind for d in drawn for seg in d.segments}
    assert kinds == set(sessions.KINDS)
    assert {d.mode for d in drawn} == {"fixed", "orbital"} and {d.light_guide_task for d in drawn} == {"damp", "hold"}
    assert any(d.switch_at is None for d in drawn) and any(d.switch_at is not None for d in drawn)
    for bad in (-1, 1.5, "3", True):
        with pytest.raises(ValueError, match="seed"):
            sessions.random_session(bad)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="duration"):
            sessions.random_session(1, None, bad)


# ------------------------------------------------------------------ reproducibility on Dask
def test_same_seeds_same_rows_on_1_and_2_workers_and_an_existing_scheduler(tmp_path):
    from dask.distributed import LocalCluster

    args = ["--sessions", "5", "--seed", "3", "--duration", "0.4"]
    assert cli_main(["campaign", *args, "--out", str(tmp_path / "w1"), "--workers", "1"]) == 0
    assert cli_main(["campaign", *args, "--out", str(tmp_path / "w2"), "--workers", "2"]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as existing:
        assert cli_main(["campaign", *args, "--out", str(tmp_path / "ext"), "--scheduler",
                         existing.scheduler_address]) == 0
    one, two, ext = (_by_session(_rows(tmp_path / d)) for d in ("w1", "w2", "ext"))
    assert set(one) == {(str(s), ("orbital", "fixed")[s % 2]) for s in range(3, 8)}
    assert one == two == ext                 # every column, margins to the last bit (repr round-trips)
    assert {r["proxsuite"] for r in one.values()} == {campaign.REPRODUCIBLE_BUILD}
    assert {r["steps"] for r in one.values()} == {"400"}
    # and the same as its replay, `simulate --seed` in a process of its own
    row = one[("4", "orbital")]
    proc = subprocess.run([PY, "-m", "orbital_manipulation.cli", "simulate", "--seed", "4", "--mode", "orbital",
                           "--duration", "0.4", "--json", str(tmp_path / "replay.json")], env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    replay = json.loads((tmp_path / "replay.json").read_text())
    assert replay["steps"] == 400 and replay["held_steps"] == int(row["held_steps"])
    assert replay["worst"] == {k[len(campaign.WORST):]: float(v) for k, v in row.items()
                               if k.startswith(campaign.WORST) and v}
    summary = json.loads((tmp_path / "w2" / "summary.json").read_text())
    assert summary["sessions"] == 5 and summary["violating_sessions"] == 0
    assert summary["simulated_hours"] == pytest.approx(5 * 0.4 / 3600)
    assert (tmp_path / "w2" / "margins.png").stat().st_size > 10_000


# ------------------------------------------------------------------ an injected violation
def test_an_injected_violation_is_found_reported_and_replayed_into_a_bag(tmp_path, cell, params):
    bad = leaky_config(tmp_path / "leaky.yaml")
    out = tmp_path / "c"
    # seed 14 in orbital mode, 1 s: the default parameters hold ...
    assert sessions.judge(sessions.random_session(14, "orbital", 1.0), cell, params)["violations"] == 0
    # ... the leaky ones do not
    rc = cli_main(["campaign", "--sessions", "2", "--seed", "14", "--modes", "orbital", "--duration", "1",
                   "--config", str(bad), "--out", str(out), "--workers", "1"])
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["violating_sessions"] >= 1
    v = next(v for v in summary["violations"] if v["seed"] == 14)
    assert v["mode"] == "orbital" and {"C_i", "C_R.light_guide_arm"} <= set(v["constraints"])
    assert summary["worst"]["C_R.light_guide_arm"]["margin"] < -1e-4
    report = (out / "report.md").read_text()
    assert v["replay"] in report
    row = next(r for r in _rows(out) if r["seed"] == "14")
    # the replay command, run as printed (the console script is this interpreter's module)
    cmd = shlex.split(v["replay"])
    assert cmd[:2] == ["orbital_manipulation", "simulate"] and "--config" in cmd
    proc = subprocess.run([PY, "-m", "orbital_manipulation.cli", *cmd[1:]], env=_env(), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "VIOLATION C_R.light_guide_arm" in proc.stdout
    bag = Path(cmd[cmd.index("--bag") + 1])
    assert (bag / "metadata.yaml").is_file() and (bag / "params.yaml").is_file()
    rep = check_bag(bag)
    found = {x.constraint: x.worst_margin for x in rep.violations}
    assert set(found) == set(row["violated"].split(";"))
    for name, margin in found.items():          # the same session, to round-off
        assert margin == pytest.approx(float(row[campaign.WORST + name]), rel=1e-9, abs=1e-12)
    assert cli_main(["report", str(bag), "--out", str(tmp_path / "r")]) == 0
    for png in ("trajectories.png", "margins.png", "orbital.png", "timing.png"):
        assert (tmp_path / "r" / png).stat().st_size > 10_000


def test_the_report_table_prints_round_off_as_zero_in_display_units(tmp_path):
    """core/units.py: a margin below zero by round-off reads 0 (SI value named), a real one mm / mrad."""
    row = {"seed": 3, "mode": "orbital", "duration_s": 1.0, "steps": 1000, "held_steps": 0, "violations": 0,
           "violated": "", "error": "", "wall_s": 1.0,
           "worst": {"velocity.needle_arm.1": -9.93733e-08, "C_R.needle_arm": 1.234e-4, "C_i": 0.05}}
    campaign.write_report(tmp_path, [row])
    lines = (tmp_path / "report.md").read_text().splitlines()
    table = {line.split("|")[1].strip(): line.split("|")[2].strip()
             for line in lines if line.startswith("| ") and "seed" not in line}
    assert table == {"velocity.needle_arm.1": "0 mrad/s (-9.9e-08 rad/s: round-off)", "C_R.needle_arm": "0.1234 mm",
                     "C_i": "50.0000 mrad"}, table


# ------------------------------------------------------------------ resume
def test_an_interrupted_campaign_resumes_where_it_stopped(tmp_path):
    """Interrupted after its first rows, a campaign keeps them and says how to resume; the same
    campaign resumed (with more sessions) runs only the missing ones. The interrupted run asks
    for far more sessions (~1 min of work) than can finish between seeing its second row and
    the signal."""
    out = tmp_path / "c"
    cmd = [PY, "-m", "orbital_manipulation.cli", "campaign", "--sessions", "400", "--duration", "0.5",
           "--out", str(out), "--workers", "1"]
    # started with SIGINT ignored, as a non-interactive shell starts a background job (CI): the
    # campaign must still stop on it (it once ran all its sessions there)
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    table = out / campaign.TABLE
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if table.is_file() and len(table.read_text().splitlines()) >= 3:     # header + 2 sessions
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the campaign ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output
    assert "run the same command again to resume" in output
    first = _rows(out)
    assert 2 <= len(first) < 400
    n = max(int(r["seed"]) for r in first) + 9          # the resumed campaign: what was done plus 8 more
    with open(table, "a") as f:                 # a row torn by a crash mid-write
        f.write("999,orbital,0.5,")
    rc = cli_main(["campaign", "--sessions", str(n), "--duration", "0.5", "--out", str(out), "--workers", "2"])
    assert rc == 0
    final = _rows(out)
    keys = [(r["seed"], r["mode"]) for r in final]
    assert len(keys) == len(set(keys)) == n
    assert {int(s) for s, _ in keys} == set(range(n))
    assert final[:len(first)] == first            # what was done is kept, not run again
    # another duration is another campaign: refused, the table untouched
    assert cli_main(["campaign", "--sessions", str(n), "--duration", "1", "--out", str(out)]) == 2
    assert _rows(out) == final


def test_a_torn_last_line_is_dropped(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("a,b\n1,2\n3,")
    header, rows = campaign.read_table(p)
    assert header == ["a", "b"] and rows == [{"a": "1", "b": "2"}]
    assert p.read_text() == "a,b\n1,2\n"


# ------------------------------------------------------------------ CLI values
@pytest.mark.parametrize("extra, option", [
    (["--sessions", "0"], "--sessions"), (["--sessions", "-3"], "--sessions"), (["--sessions", "x"], "--sessions"),
    (["--duration", "0"], "--duration"), (["--duration", "nan"], "--duration"), (["--duration", "inf"], "--duration"),
    (["--duration", "-1"], "--duration"), (["--seed", "-1"], "--seed"), (["--workers", "0"], "--workers"),
    (["--workers", "-2"], "--workers"), (["--modes", "orbital,spin"], "--modes"), (["--modes", ","], "--modes"),
    (["--scheduler", "localhost"], "--scheduler"),
])
def test_bad_campaign_values_exit_2_naming_the_option(tmp_path, capsys, extra, option):
    argv = ["campaign", "--sessions", "2", "--out", str(tmp_path / "c"), *extra]
    with pytest.raises(SystemExit) as exc:
        cli_main(argv)
    assert exc.value.code == 2
    assert option in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_bad_campaign_combinations_exit_2(tmp_path, capsys):
    out = str(tmp_path / "c")
    assert cli_main(["campaign", "--sessions", "1", "--out", out, "--workers", "2",
                     "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    assert "--scheduler" in capsys.readouterr().err
    assert cli_main(["campaign", "--sessions", "1", "--out", out, "--config", str(tmp_path / "missing.yaml")]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text(Path(default_config_path()).read_text().replace("rate_hz: 1000.0", "rate_hz: -1.0"))
    assert cli_main(["campaign", "--sessions", "1", "--out", out, "--config", str(bad)]) == 2
    assert "controller.rate_hz" in capsys.readouterr().err


@pytest.mark.parametrize("extra, option", [
    (["--seed", "-1"], "--seed"), (["--duration", "nan"], "--duration"), (["--duration", "0"], "--duration"),
    (["--radius-mm", "-1"], "--radius-mm"),
])
def test_bad_simulate_values_exit_2(capsys, extra, option):
    with pytest.raises(SystemExit) as exc:
        cli_main(["simulate", *extra])
    assert exc.value.code == 2
    assert option in capsys.readouterr().err


def test_simulate_never_overwrites_a_bag(tmp_path, capsys):
    (tmp_path / "bag").mkdir()
    assert cli_main(["simulate", "--seed", "1", "--duration", "0.1", "--bag", str(tmp_path / "bag")]) == 2
    assert "exists" in capsys.readouterr().err


def test_an_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    import socket

    with socket.socket() as s:          # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = cli_main(["campaign", "--sessions", "1", "--out", str(tmp_path / "c"), "--scheduler", f"tcp://127.0.0.1:{port}"])
    assert rc == 2
    assert f"cannot connect to the Dask scheduler at tcp://127.0.0.1:{port}" in capsys.readouterr().err
