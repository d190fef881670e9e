"""What a new user types wrong on the command line or in a parameter file: every
numeric option of every subcommand refuses negative, zero-where-meaningless and non-finite
values with a message naming the option and exit code 2, before anything starts (no node, no
bag); unknown keys get the closest valid one; ``simulate --config`` takes a partial file."""

from __future__ import annotations

import json

import pytest

from orbital_manipulation.cli import main as cli_main

BAD = [
    ("launch", "--duration", "-1"), ("launch", "--duration", "nan"), ("launch", "--duration", "inf"),
    ("launch", "--connect-timeout", "-1"), ("launch", "--connect-timeout", "nan"),
    ("launch", "--rate-hz", "0"), ("launch", "--rate-hz", "-5"), ("launch", "--rate-hz", "1e9"),
    ("launch", "--rate-hz", "fast"),
    ("simulate", "--duration", "0"), ("simulate", "--duration", "nan"), ("simulate", "--radius-mm", "-3"),
    ("study manipulability --out X", "--targets", "0"), ("study manipulability --out X", "--workers", "0"),
    ("study manipulability --out X", "--workers", "1.5"), ("study manipulability --out X", "--max-time", "-1"),
    ("study manipulability --out X", "--reached-tol-mm", "nan"),
    ("study fov --out X", "--grid-mm", "0"), ("study fov --out X", "--speed-mm-s", "-5"),
    ("study fov --out X", "--raster-half-mm", "inf"), ("study fov --out X", "--line-spacing-mm", "0"),
    ("report BAG --out X", "--max-samples", "0"),
    ("bench", "--steps", "-10"), ("bench", "--graph-seconds", "0"),
]


@pytest.mark.parametrize("command, option, value", BAD)
def test_bad_numbers_exit_2_naming_the_option_before_anything_starts(command, option, value, capsys, tmp_path,
                                                                     monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        cli_main([*command.split(), option, value])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}:" in err and value.lower() in err.lower(), err
    assert list(tmp_path.iterdir()) == []          # no bag, no run folder, no output


def _write(path, text):
    path.write_text(text)
    return path


def test_an_unknown_shared_key_is_named_as_shared_with_the_closest_valid_key(tmp_path, capsys):
    cfg = _write(tmp_path / "etaa.yaml", "/**:\n  ros__parameters:\n    controller:\n      etaa: 1.0\n")
    assert cli_main(["launch", "--config", str(cfg), "--bag", str(tmp_path / "bag")]) == 2
    err = capsys.readouterr().err
    assert "'controller.etaa': unknown shared key; did you mean 'controller.eta'?" in err, err
    assert "(node " not in err and "shared by every node" in err, err
    assert not (tmp_path / "bag").exists()
    # a node's own key put in the shared section: say whose it is
    cfg = _write(tmp_path / "node_key.yaml", "/**:\n  ros__parameters:\n    instrument_length: 0.02\n")
    assert cli_main(["launch", "--config", str(cfg), "--bag", str(tmp_path / "bag")]) == 2
    err = capsys.readouterr().err
    assert "'instrument_length' is a parameter of node(s) ['eye_model']" in err and "/**/eye_model" in err, err


def test_simulate_config_takes_a_partial_file_like_launch(tmp_path, capsys):
    cfg = _write(tmp_path / "fixed.yaml", "/**:\n  ros__parameters:\n    controller:\n      mode: fixed\n")
    out = tmp_path / "sim.json"
    assert cli_main(["simulate", "--config", str(cfg), "--duration", "0.05", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["mode"] == "fixed"
    bad = _write(tmp_path / "bad.yaml", "/**:\n  ros__parameters:\n    controller:\n      etaa: 1.0\n")
    assert cli_main(["simulate", "--config", str(bad), "--duration", "0.05"]) == 2
    assert "did you mean 'controller.eta'?" in capsys.readouterr().err


def test_a_retry_deadline_past_the_step_deadline_is_refused_naming_the_key(tmp_path, capsys):
    """controller.step_budget.retry_fraction (how long the retry of a failed solve may run) must be
    below vfi_controller step_deadline (a longer step is dropped): refused before anything starts."""
    cfg = _write(tmp_path / "retry.yaml", "/**:\n  ros__parameters:\n    controller:\n      step_budget:\n"
                                          "        retry_fraction: 2.0\n")
    assert cli_main(["launch", "--config", str(cfg), "--bag", str(tmp_path / "bag")]) == 2
    err = capsys.readouterr().err
    assert "'controller.step_budget.retry_fraction': must be below vfi_controller step_deadline (2.0 T)" in err, err
    assert not (tmp_path / "bag").exists()


def test_a_bad_publisher_placement_is_refused_naming_the_key(tmp_path, capsys):
    cfg = _write(tmp_path / "pub.yaml", "/**/control_host:\n  ros__parameters:\n    publisher_cpus: both\n")
    assert cli_main(["launch", "--config", str(cfg), "--bag", str(tmp_path / "bag")]) == 2
    err = capsys.readouterr().err
    assert "publisher_cpus" in err and "must be one of ['loop', 'others']" in err, err
    assert not (tmp_path / "bag").exists()
