"""The evaluation harness: seeded jobs, serial and parallel runs agree, the paper's summary numbers,
and ``moddec evaluate`` end to end."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from moddec.common.evaluation import AGENTS, evaluate, make_runner, plan_jobs, summarise, summary_markdown, write_rows
from moddec.common.scenarios import get_scenario
from moddec.cli import main

PNG = b"\x89PNG\r\n\x1a\n"


def test_plan_jobs_gives_every_scenario_the_same_seeds_in_chunks():
    a, b = get_scenario("overtake"), get_scenario("crossroad_merge@25")
    jobs = plan_jobs("rule-based", [a, b], episodes=3, seed=10, chunk=2)
    assert [(j.scenario.label, j.seeds) for j in jobs] == [
        ("overtake", (10, 11)), ("overtake", (12,)), ("crossroad_merge@25", (10, 11)), ("crossroad_merge@25", (12,))]
    assert {j.agent for j in jobs} == {"rule-based"}


@pytest.mark.slow
def test_serial_and_parallel_runs_give_identical_rows():
    cfg = get_scenario("crossroad_merge@25").model_copy(update={"time_limit": 3.0})
    serial = evaluate(plan_jobs("rule-based", [cfg], 2, seed=4), workers=1)           # one job, one driver
    parallel = evaluate(plan_jobs("rule-based", [cfg], 2, seed=4, chunk=1), workers=2)  # a job per worker
    assert [r["seed"] for r, _ in serial] == [4, 5]
    assert [r for r, _ in serial] == [r for r, _ in parallel]
    assert [p for _, p in serial] == [p for _, p in parallel]
    for row, path in serial:
        assert row["agent"] == "rule-based" and row["scenario"] == "crossroad_merge@25"
        assert row["reason"] == "timeout" and row["ticks"] == 60
        assert np.asarray(path).shape[1] == 2 and len(path) >= 2


def _row(scenario, reason, t, accel, jerk):
    return {"scenario": scenario, "reason": reason, "success": reason == "success",
            "collision": reason == "collision", "time_taken": t, "mean_abs_accel": accel, "mean_abs_jerk": jerk}


ROWS = [_row("a", "success", 10.0, 1.0, 0.5), _row("b", "collision", 4.0, 2.0, 3.0),
        _row("a", "collision", 3.0, 2.0, 0.5), _row("a", "success", 14.0, 3.0, 1.5),
        _row("a", "timeout", 60.0, 4.0, 1.5)]


def test_summarise_by_hand():
    a, b = summarise(ROWS)
    assert (a.scenario, b.scenario) == ("a", "b")  # in order of first appearance
    assert a.episodes == 4 and a.success_rate == 50.0 and a.collision_rate == 25.0
    # time over successes only: 10, 14 -> mean 12, population std 2
    assert a.time_mean == pytest.approx(12.0) and a.time_std == pytest.approx(2.0)
    # comfort over all: accel 1..4 -> 2.5, sqrt((2.25 + 0.25 + 0.25 + 2.25) / 4); jerk .5 .5 1.5 1.5 -> 1, 0.5
    assert a.accel_mean == pytest.approx(2.5) and a.accel_std == pytest.approx(math.sqrt(1.25))
    assert a.jerk_mean == pytest.approx(1.0) and a.jerk_std == pytest.approx(0.5)
    assert a.reasons == {"success": 2, "collision": 1, "timeout": 1}
    assert b.episodes == 1 and b.success_rate == 0.0 and b.collision_rate == 100.0
    assert math.isnan(b.time_mean) and math.isnan(b.time_std)
    assert b.accel_mean == 2.0 and b.accel_std == 0.0 and b.reasons == {"collision": 1}


def test_summary_markdown_has_a_row_per_scenario():
    md = summary_markdown("rule-based", summarise(ROWS))
    lines = md.strip().splitlines()
    assert lines[0] == "### rule-based" and lines[2].startswith("| scenario |")
    body = [l for l in lines if l.startswith("| a |") or l.startswith("| b |")]
    assert len(body) == 2 and len(lines) == 6
    a, b = body
    assert "| 4 | 25.0 | 50.0 | 12.00 ± 2.00 | 2.50 ± 1.12 | 1.00 ± 0.50 |" in a
    assert a.endswith("success 2, collision 1, timeout 1 |")
    assert "| 1 | 100.0 | 0.0 | – |" in b


def test_unknown_agent_names_the_valid_ones():
    with pytest.raises(KeyError, match="unknown agent 'robot'") as err:
        make_runner("robot")
    assert all(name in str(err.value) for name in AGENTS)
    result = CliRunner().invoke(main, ["evaluate", "-a", "robot", "-s", "overtake", "-n", "1"])
    assert result.exit_code == 2 and "rule-based" in result.output and "Traceback" not in result.output


def test_write_rows_round_trips(tmp_path):
    path = write_rows(ROWS, tmp_path / "deep" / "rows.jsonl")
    assert [json.loads(l) for l in path.read_text().splitlines()] == ROWS
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.slow
def test_cli_evaluate_writes_rows_summary_and_plots(tmp_path):
    out = tmp_path / "eval"
    result = subprocess.run([sys.executable, "-m", "moddec.cli", "evaluate", "-a", "rule-based", "-s",
                             "crossroad_merge@25", "-n", "2", "-j", "1", "--out", str(out)],
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr
    rows = [json.loads(l) for l in (out / "episodes.jsonl").read_text().splitlines()]
    assert [(r["scenario"], r["seed"], r["agent"]) for r in rows] == [("crossroad_merge@25", 0, "rule-based"),
                                                                      ("crossroad_merge@25", 1, "rule-based")]
    md = (out / "summary.md").read_text()
    row = next(l for l in md.splitlines() if l.startswith("| crossroad_merge@25 |"))
    success = 100.0 * sum(r["success"] for r in rows) / 2
    assert f"| 2 | {100.0 * sum(r['collision'] for r in rows) / 2:.1f} | {success:.1f} |" in row
    assert row in result.stdout
    for png in ("summary.png", "paths_crossroad_merge_25.png"):
        data = (out / png).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000
