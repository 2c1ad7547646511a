"""The moddec command line, run as a user runs it."""

import json
import subprocess
import sys

import imageio.v3 as iio
import pytest
from click.testing import CliRunner

from moddec.common.scenarios import SCENARIOS
from moddec.cli import main

BANNER = "pybullet build time"


def test_scenarios_lists_every_scenario_and_its_speeds():
    result = CliRunner().invoke(main, ["scenarios"])
    assert result.exit_code == 0
    for name, cfg in SCENARIOS.items():
        line = next(l for l in result.output.splitlines() if l.startswith(name + " "))
        for v in cfg.speed_envs:
            assert f"{v:g}" in line
    dumped = json.loads(CliRunner().invoke(main, ["scenarios", "--json"]).output)
    assert dumped["roundabout_merge"]["speed_envs"] == [21.0, 25.0, 35.0]
    assert "21, 25, (15 unseen)" in next(l for l in result.output.splitlines() if l.startswith("crossroad_merge "))


def test_training_on_an_unknown_scenario_names_the_valid_ones(tmp_path):
    result = CliRunner().invoke(main, ["train", "-s", "nowhere", "--steps", "512", "--out", str(tmp_path / "t")])
    assert result.exit_code == 2 and "unknown scenario 'nowhere'; valid: empty_town" in result.output, result.output
    assert not any(tmp_path.iterdir())


def test_nothing_is_demonstrated_or_trained_at_an_unseen_speed(tmp_path):
    for args, doing in ((["demos", "collect", "-s", "crossroad_merge@15", "--keep", "1", "--out", str(tmp_path / "d")],
                         "demonstrated"),
                        (["train", "-s", "crossroad_merge@15", "--steps", "512", "--out", str(tmp_path / "t")], "trained")):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 2, result.output
        assert f"crossroad_merge@15 is an unseen speed, for evaluation only: nothing is {doing} there" in result.output
        assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_sim_writes_a_gif_and_metrics(tmp_path):
    out = tmp_path / "sim"
    result = subprocess.run(
        [sys.executable, "-m", "moddec.cli", "sim", "--scenario", "roundabout_merge@25", "--time-limit", "3",
         "--fps", "5", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert BANNER not in result.stdout and BANNER not in result.stderr   # the scene imported PyBullet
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


@pytest.mark.slow
def test_no_command_prints_pybullets_banner():
    # PyBullet's C extension prints it as it loads, past sys.stdout: only the file descriptors see it
    code = "import moddec.common.sim.scene, moddec.common.sim.render; print('imported')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout == "imported\n" and BANNER not in r.stderr, (r.stdout, r.stderr)
    r = subprocess.run([sys.executable, "-m", "moddec", "scenarios"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("name ") and BANNER not in r.stdout + r.stderr


def test_the_command_line_registers_every_command_module_explicitly():
    from moddec import demos_cli, services_cli, train_cli

    for module in (demos_cli, services_cli, train_cli):
        assert all(main.commands[c.name] is c for c in module.COMMANDS)
        assert all(main.commands["bench"].commands[c.name] is c for c in module.BENCH_COMMANDS)
    r = subprocess.run([sys.executable, "-c", "import sys, moddec.cli; print(sorted(m for m in sys.modules if m in "
                        "('torch', 'pybullet', 'zenoh', 'numpy')))"], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "[]", r.stdout + r.stderr   # `moddec --help` loads none of the heavy libraries


def test_progress_in_logs_is_lines_with_the_rate_and_the_time_left(monkeypatch):
    from moddec.common import progress as pg

    monkeypatch.setattr(pg, "interactive", lambda: False)     # compose, CI, redirected output
    lines = []
    monkeypatch.setattr(pg, "_write", lines.append)
    clock = [0.0]
    monkeypatch.setattr(pg.time, "monotonic", lambda: clock[0])
    with pg.progress(total=100, desc="collecting", unit="episode") as bar:
        assert isinstance(bar, pg.LineProgress)
        for _ in range(40):          # one episode every 0.5 s: lines at the 10 % steps and every 10 s
            clock[0] += 0.5
            bar.update(1)
        assert bar.eta_s == 30.0
    assert lines[0].startswith("collecting: 0/100 episode (0 %)")
    assert any(line.startswith("collecting: 20/100 episode (20 %)") and "about 0:40 left" in line for line in lines)
    assert any("40/100 episode (40 %)" in line and "2 episode/s" in line for line in lines)
    assert lines[-1].endswith("— done") and len(lines) <= 8


def test_the_learner_refuses_a_missing_dataset_before_it_connects(tmp_path):
    # no router listens on port 1: the dataset error must come first, not after the connect time-out
    r = subprocess.run([sys.executable, "-m", "moddec", "learner", "--dataset", str(tmp_path / "nowhere"),
                        "--router", "tcp/127.0.0.1:1", "--connect-timeout", "30", "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nowhere does not exist" in r.stderr and "router" not in r.stderr, r.stderr
