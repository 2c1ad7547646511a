"""The moddec command line, run as a user runs it."""

import json
import subprocess
import sys

import imageio.v3 as iio
from click.testing import CliRunner

from moddec.common.scenarios import SCENARIOS
from moddec.cli import main


def test_scenarios_lists_every_scenario_and_its_speeds():
    result = CliRunner().invoke(main, ["scenarios"])
    assert result.exit_code == 0
    for name, cfg in SCENARIOS.items():
        line = next(l for l in result.output.splitlines() if l.startswith(name + " "))
        for v in cfg.speed_envs:
            assert f"{v:g}" in line
    dumped = json.loads(CliRunner().invoke(main, ["scenarios", "--json"]).output)
    assert dumped["roundabout_merge"]["speed_envs"] == [21.0, 25.0, 35.0]


def test_sim_writes_a_gif_and_metrics(tmp_path):
    out = tmp_path / "sim"
    result = subprocess.run(
        [sys.executable, "-m", "moddec.cli", "sim", "--scenario", "roundabout_merge@25", "--time-limit", "3",
         "--fps", "5", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["scenario"] == "roundabout_merge@25"
    assert rows[0]["reason"] == "timeout" and rows[0]["ticks"] == 60
    frames = iio.imread(out / "roundabout_merge_25.gif", index=None)
    assert frames.shape[0] == 16 and frames.shape[-1] == 3  # ticks 0, 4, ..., 60 at 5 fps
    assert (out / "roundabout_merge_25_paths.png").stat().st_size > 10_000


def test_unknown_scenario_is_a_clear_error_listing_the_valid_ones():
    result = CliRunner().invoke(main, ["sim", "--scenario", "moon_landing"])
    assert result.exit_code == 2
    assert "unknown scenario 'moon_landing'" in result.output
    assert "roundabout_merge" in result.output and "Traceback" not in result.output
    bad = CliRunner().invoke(main, ["sim", "--scenario", "overtake", "--episodes", "0"])
    assert bad.exit_code == 2 and "--episodes" in bad.output
