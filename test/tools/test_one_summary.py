"""One run, one set of numbers: what `launch` prints after a run, what `bench` stores and what
`report` writes all come from bags/summary.py, so on one bag they agree (the stored bag of
release 0.1.0, test/data/bags/)."""

import json
import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.ros.launch.summary import launch_summary
from orbital_manipulation.tools.bench.graph import bag_figures

STORED = Path(__file__).resolve().parents[1] / "data" / "bags" / "composed_orbital_0.1.0"


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert cli_main(["report", str(STORED), "--out", str(out / "r")]) == 0
    report = json.loads((out / "r" / "summary.json").read_text())
    run = SimpleNamespace(bag=STORED, cpu={}, cpu_wall=0.0, monitor=SimpleNamespace(latency_ns=[]), wall=28.0,
                          layout="composed", load=0.5, window=[None, None])
    _, printed, launched = launch_summary(run, 0)
    return report, "\n".join(printed), launched, bag_figures(STORED, None)


def _printed(text: str, pattern: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in the launcher's summary:\n{text}"
    return float(m.group(1))


def test_tracking_error_is_one_figure(three):
    report, printed, launched, _ = three
    median = report["tracking_mm"]["median"]
    assert median > 0 and launched["tracking_mm"]["median"] == median
    assert _printed(printed, r"tracking error median ([0-9.]+) mm") == pytest.approx(median, abs=5e-4)


def test_control_rate_is_one_figure_from_the_full_rate_stream(three):
    report, printed, launched, bench = three
    rate = report["control"]["rate_hz"]
    assert report["control"]["source"] == "/controller/servo_jp" == bench["command_topic"]
    assert launched["control"]["rate_hz"] == rate == bench["achieved_rate_hz"]
    assert _printed(printed, r"control rate\s+([0-9.]+) Hz") == pytest.approx(rate, abs=0.05)


def test_latency_is_one_figure_device_sample_to_arm_command(three):
    report, printed, launched, bench = three
    lat = report["latency_ms"]
    assert lat["samples"] > 0 and launched["latency_ms"] == lat
    assert bench["latency_ms_median"] == lat["median"] and bench["latency_ms_p99"] == lat["p99"]
    assert _printed(printed, r"device sample -> arm command median ([0-9.]+) ms") == pytest.approx(lat["median"],
                                                                                                   abs=5e-3)
