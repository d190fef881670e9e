"""One unit per quantity, named: margins print with their own unit, and a margin
within round-off below zero does not print as -0.0000 (which reads like a crossing)."""

import re

from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.core.units import format_margin, margin_unit, si_unit


def test_each_margin_has_one_display_unit():
    assert margin_unit("C_R.needle_arm") == (1e3, "mm") and si_unit("C_R.needle_arm") == "m"
    assert margin_unit("D_OM.lower")[1] == "mm"
    assert margin_unit("C_i")[1] == "mrad" and margin_unit("C_i.forward")[1] == "mm"
    assert margin_unit("C_j.upper.needle_arm_joint2")[1] == "mrad"
    assert margin_unit("velocity.needle_arm_joint1") == (1e3, "mrad/s") and si_unit("velocity.x") == "rad/s"


def test_round_off_is_not_printed_as_a_negative_zero():
    text = format_margin("velocity.needle_arm_joint1", -1.2e-7)
    assert "-0.0000" not in text and text.startswith("0 mrad/s") and "round-off" in text, text
    assert format_margin("C_R.needle_arm", 1.44e-4) == "0.1440 mm"
    assert format_margin("C_R.needle_arm", -5e-4).endswith("CROSSED")
    assert format_margin("C_i", 0.0123) == "12.3000 mrad"


def test_simulate_names_the_unit_of_its_tightest_margin(capsys):
    assert cli_main(["simulate", "--duration", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "mm or mrad" not in out
    assert re.search(r"tightest constraint: \S+ margin -?[0-9.]+ (mm|mrad|mrad/s)\b", out), out
