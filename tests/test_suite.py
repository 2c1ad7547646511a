"""The experiment suite (`moddec paper`): units keyed by configuration and code, never redone once
finished, resumed after a kill with the results an uninterrupted run gives."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from moddec.common.provenance import closure_hash, import_closure, source_hash
from moddec.suite import (BEGIN, END, RESULTS_CODE, SuiteError, _write_state, load_suite, plan_units, read_state, select_units,
                          status_lines, unit_folder, units_to_run, write_report)

TINY = """
[defaults]
episodes = 2
eval_seed = 500000

[[experiments]]
name = "tiny"
title = "Two fixed agents on one sub-environment"
scenarios = ["crossroad_merge@25"]
fixed = ["rule-based", "expert"]
"""


def _suite_file(tmp_path: Path, text: str = TINY) -> Path:
    path = tmp_path / "suite.toml"
    path.write_text(text)
    return path


def _paper(args: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "moddec", "paper", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True, **kw)


def test_the_paper_suite_plans_every_table1_cell_and_keys_follow_the_configuration(tmp_path):
    suite = load_suite()
    units = plan_units(suite, "code-a")
    names = {u.name for u in units}
    assert "train/lbm/crossroad_merge/seed2" in names and "eval/lbm-greedy/crossroad_merge/crossroad_merge@21/seed0" in names
    assert "eval/lbm/empty_town/empty_town_b/seed0" in names   # the town transfer is evaluated, never trained on
    assert not any(n.startswith("train/") and "empty_town_b" in n for n in names)
    joint = "single_lane_following+crossroad_merge+roundabout_merge+crossroad_turn_left"
    assert f"train/lbm/{joint}/seed0" in names and f"eval/lbm/{joint}/overtake/seed0" in names   # distillation
    assert "eval/rule-based/roundabout_merge@35" in names and "demos/overtake" in names
    place = {u.key: i for i, u in enumerate(units)}
    assert all(place[d] < place[u.key] for u in units for d in u.deps)      # dependencies first
    seed_of = [int(u.name.rsplit("/seed", 1)[1].split("/")[0]) if "/seed" in u.name else 0 for u in units]
    assert seed_of == sorted(seed_of)                                       # a whole seed-0 table before seed 1
    # a unit's key is its configuration, its dependencies' keys and the code: another code version renames them all
    again = {u.name: u.key for u in plan_units(suite, "code-a")}
    other = {u.name: u.key for u in plan_units(suite, "code-b")}
    assert again == {u.name: u.key for u in units} and not set(again.values()) & set(other.values())
    assert len({u.key for u in units}) == len(units)


def test_the_code_version_ignores_docstrings_and_comments_but_not_code():
    a = 'def f(x):\n    """Doubles."""\n    return 2 * x  # twice\n'
    b = 'def f(x):\n    """Twice x, documented otherwise."""\n    # a comment\n    return 2 * x\n'
    c = 'def f(x):\n    """Doubles."""\n    return 3 * x\n'
    assert source_hash(a) == source_hash(b) != source_hash(c)


def test_the_code_version_covers_the_code_a_unit_can_reach_and_only_that(tmp_path, monkeypatch):
    pkg = tmp_path / "closurepkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("X = 1\n")
    (pkg / "run.py").write_text("def go():\n    from .sub import deep\n    return deep.f()\n")
    (pkg / "sub" / "deep.py").write_text("from closurepkg.sub import X\ndef f():\n    return X\n")
    (pkg / "service.py").write_text("import closurepkg.run\ndef serve():\n    return 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert set(import_closure("closurepkg.run", ("closurepkg",))) == \
        {"closurepkg", "closurepkg.run", "closurepkg.sub", "closurepkg.sub.deep"}    # a lazy import counts
    before = closure_hash("closurepkg.run", ("closurepkg",))
    (pkg / "service.py").write_text("import closurepkg.run\ndef serve():\n    return 1\n")
    assert closure_hash("closurepkg.run", ("closurepkg",)) == before      # unreachable from the start
    (pkg / "sub" / "deep.py").write_text("from closurepkg.sub import X\ndef f():\n    return X + 1\n")
    assert closure_hash("closurepkg.run", ("closurepkg",)) != before
    # moddec's results' code: what the units run, not the distributed system or the benchmarks
    reach = import_closure("moddec.suite", RESULTS_CODE)
    assert {"moddec.learner.trainer", "moddec.common.sim.scene", "moddec.common.demos.inference",
            "moddec.common.demos.collect", "moddec.common.evaluation", "moddec.common.planning.speed_qp"} <= set(reach)
    assert not {"moddec.learner.service", "moddec.learner.intake", "moddec.common.wire.session",
                "moddec.common.demos.bench"} & set(reach)


RUN_EVERY_UNIT = """
import json, sys
from pathlib import Path
from moddec.suite import RESULTS_CODE, load_suite, plan_units, run_unit
units = plan_units(load_suite(Path(sys.argv[1])), "code")
for u in units:
    run_unit(u, Path(sys.argv[2]), "test")
print(json.dumps(sorted(m for m in sys.modules if any(m == p or m.startswith(p + ".") for p in RESULTS_CODE))))
"""


@pytest.mark.slow
def test_running_every_kind_of_unit_imports_nothing_outside_the_code_version(tmp_path):
    text = ("[defaults]\nsteps = 512\nepisodes = 1\ndemo_keep = 1\ndemo_attempts = 4\ninfer_episodes = 1\n"
            "[agents.lbm]\nalgo = 'lbm'\n"
            "[[experiments]]\nname = 'e'\nscenarios = ['single_lane_following']\nfixed = ['rule-based']\n"
            "greedy = ['lbm']\n[experiments.train]\nlbm = [0]\n")
    r = subprocess.run([sys.executable, "-c", RUN_EVERY_UNIT, str(_suite_file(tmp_path, text)), str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    imported = set(json.loads(r.stdout.strip().splitlines()[-1]))
    assert {"moddec.learner.trainer", "moddec.common.demos.inference", "moddec.common.evaluation"} <= imported
    assert imported <= set(import_closure("moddec.suite", RESULTS_CODE)), \
        sorted(imported - set(import_closure("moddec.suite", RESULTS_CODE)))


@pytest.mark.parametrize("text, match", [
    ("[agents.x]\nalgo = 'lbm'\nwarm_starts = 3\n", "no setting 'warm_starts'"),
    ("[agents.x]\nalgo = 'lbm'\nlearner = { optimiser = 'trpo' }\n", r"learner has no setting 'optimiser'"),
    ("[agents.x]\nalgo = 'dqn'\n", "dqn"),
    ("[[experiments]]\nname = 'e'\nscenarios = ['nowhere']\n", "nowhere"),
    ("[[experiments]]\nname = 'e'\nscenarios = ['overtake']\n[experiments.train]\nlbm = [0]\n", "does not define"),
    ("[[experiments]]\nname = 'e'\nscenarios = ['crossroad_merge@16']\n", r"16.0 km/h is not a sub-environment"),
    ("[[experiments]]\nname = 'e'\nscenarios = ['crossroad_merge@15']\n", r"experiment .e.: crossroad_merge@15 is an unseen speed, for evaluation only: nothing is demonstrated or trained there"),
    ("[[experiments]]\nname = 'e'\nscenarios = ['crossroad_merge@25']\ntransfer = { 'crossroad_merge@25' = ['roundabout_merge@30'] }\n",
     "transfer or unseen: roundabout_merge: speed 30.0"),
])
def test_a_suite_file_that_cannot_run_is_refused_naming_the_problem(tmp_path, text, match):
    with pytest.raises(SuiteError, match=match):
        load_suite(_suite_file(tmp_path, text))


def test_the_suites_inferred_demonstrations_reach_every_training_run_and_an_agents_infer_settings_add_to_them(tmp_path):
    text = ("[defaults]\ninfer_episodes = 7\n[agents.lbm]\nalgo = 'lbm'\n[agents.late]\nalgo = 'lbm'\n"
            "infer = { reaction = 0.0 }\n[[experiments]]\nname = 'e'\nscenarios = ['overtake']\nfixed = []\n"
            "[experiments.train]\nlbm = [0]\nlate = [0]\n")
    units = {u.name: u for u in plan_units(load_suite(_suite_file(tmp_path, text)), "code")}
    assert units["train/lbm/overtake/seed0"].config["train"]["infer"] == {"max_episodes": 7}
    assert units["train/late/overtake/seed0"].config["train"]["infer"] == {"max_episodes": 7, "reaction": 0.0}
    assert load_suite().infer_episodes == 30       # the paper's protocol, more than moddec train's quick default
    with pytest.raises(SuiteError, match="infer_episodes"):
        load_suite(_suite_file(tmp_path, "[defaults]\ninfer_episodes = -1\n"))


def test_a_first_pass_selects_agents_and_seeds_with_what_they_need_and_keeps_the_keys():
    units = plan_units(load_suite(), "code-a", only=("table1",))
    chosen = select_units(units, ("lbm", "rule-based"), (0,))
    names = [u.name for u in chosen]
    assert "train/lbm/crossroad_merge/seed0" in names and "eval/lbm-greedy/crossroad_merge/crossroad_merge@21/seed0" in names
    assert "eval/rule-based/roundabout_merge@35" in names and "demos/crossroad_merge" in names
    assert not [n for n in names if "seed1" in n or "seed2" in n or "/e2e" in n or "/expert/" in n or "/bc/" in n]
    assert [u for u in units if u in chosen] == chosen                 # the plan's order and the same keys
    assert {d for u in chosen for d in u.deps} <= {u.key for u in chosen}
    assert select_units(units) == [u for u in units if u.kind != "demos" or
                                   any(u.key in v.deps for v in units)]   # no filter: everything that is needed


def test_a_folder_restored_without_its_demonstrations_runs_only_what_is_missing(tmp_path):
    units = plan_units(load_suite(), "code-a", only=("table1",))
    chosen = select_units(units, ("lbm", "rule-based"), (0,))
    by_name = {u.name: u for u in chosen}
    assert {u.key for u in units_to_run(chosen, tmp_path)} == {u.key for u in chosen}   # nothing done: all of it
    # the left turn's run and its evaluations were committed; its demonstrations (a dataset) were not
    turn = [u for u in chosen if "crossroad_turn_left" in u.name and u.kind != "demos"]
    for u in turn:
        _write_state(tmp_path, u, state="done", wall_s=1.0)
    left = {u.name for u in units_to_run(chosen, tmp_path)}
    assert "demos/crossroad_turn_left" not in left and not [n for n in left if "crossroad_turn_left" in n]
    assert {"demos/crossroad_merge", "train/lbm/crossroad_merge/seed0"} <= left
    # one evaluation of the run is missing: it needs only the finished run, still not the dataset
    evaluation = by_name["eval/lbm/crossroad_turn_left/crossroad_turn_left@26/seed0"]
    _write_state(tmp_path, evaluation, state="interrupted")
    left = {u.name for u in units_to_run(chosen, tmp_path)}
    assert evaluation.name in left and "demos/crossroad_turn_left" not in left
    # the run it evaluates is missing too: now the run and its demonstrations are needed again
    train = by_name["train/lbm/crossroad_turn_left/seed0"]
    _write_state(tmp_path, train, state="failed")
    assert {"demos/crossroad_turn_left", train.name, evaluation.name} <= {u.name for u in units_to_run(chosen, tmp_path)}
    # a run whose evaluations are all done is not redone either
    _write_state(tmp_path, evaluation, state="done", wall_s=1.0)
    assert not [u for u in units_to_run(chosen, tmp_path) if "crossroad_turn_left" in u.name]
    _write_state(tmp_path, train, state="done", wall_s=1.0)
    lines = status_lines(chosen, tmp_path, 2)
    assert any(line.startswith("not needed") and "demos/crossroad_turn_left" in line for line in lines)
    assert "1 not needed" in lines[-1]


def test_an_unknown_agent_is_refused_naming_the_suites_agents(tmp_path):
    r = subprocess.run([sys.executable, "-m", "moddec", "paper", "--agent", "nope", "--status", "--out", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "no agent named nope" in r.stdout + r.stderr and "rule-based" in r.stdout + r.stderr


def test_an_unknown_experiment_in_only_is_refused(tmp_path):
    with pytest.raises(SuiteError, match="no experiment named nope"):
        plan_units(load_suite(_suite_file(tmp_path)), "c", only=("nope",))


def _wait_for(predicate, timeout: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        if proc.poll() is not None:
            raise AssertionError(f"moddec paper ended early:\n{proc.stdout.read()}")
        time.sleep(0.1)
    raise AssertionError("timed out")


@pytest.mark.slow
def test_a_killed_suite_resumes_without_redoing_anything_and_gives_the_uninterrupted_results(tmp_path):
    suite_file = _suite_file(tmp_path, TINY.replace("episodes = 2", "episodes = 3"))
    suite = load_suite(suite_file)
    out, results = tmp_path / "out", tmp_path / "results"
    units = plan_units(suite, _code())        # the keys `moddec paper` computes from the same code
    first, second = units                          # rule-based first, then the expert

    def state(name: str) -> dict:
        return read_state(out, next(u for u in units if u.name == name))

    def rows(name: str) -> list[str]:
        path = unit_folder(out, next(u for u in units if u.name == name)) / "episodes.jsonl"
        return path.read_text().splitlines() if path.exists() else []

    def logged(name: str) -> str:
        path = unit_folder(out, next(u for u in units if u.name == name)) / "unit.log"
        return path.read_text() if path.exists() else ""

    proc = _paper(["--suite", str(suite_file), "--out", str(out), "--results", str(results), "-j", "1"])
    try:   # kill it (the whole process group, workers included) once the second unit is a third done
        # (its row written and logged: the unit writes the row, then the log line)
        _wait_for(lambda: state(first.name).get("state") == "done" and len(rows(second.name)) >= 1
                  and "episode 1/3" in logged(second.name), 240, proc)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    done_before = state(first.name)
    half = rows(second.name)
    assert state(second.name)["state"] == "running" and len(half) == 1

    status = subprocess.run([sys.executable, "-m", "moddec", "paper", "--suite", str(suite_file), "--out", str(out),
                             "--status"], capture_output=True, text=True, timeout=120)
    assert status.returncode == 0, status.stderr
    assert "interrupted" in status.stdout and "1 done" in status.stdout
    assert "33 % done" in next(line for line in status.stdout.splitlines() if second.name in line)   # 1 of 3 episodes

    again = _paper(["--suite", str(suite_file), "--out", str(out), "--results", str(results), "-j", "1"])
    log, _ = again.communicate(timeout=300)
    assert again.returncode == 0, log
    assert f"started {first.name}" not in log and f"started {second.name}" in log     # nothing finished is redone
    assert state(first.name) == done_before
    assert rows(second.name)[:1] == half and len(rows(second.name)) == 3              # the episode done is kept
    unit_log = (unit_folder(out, second) / "unit.log").read_text()
    assert unit_log.count("episode 1/3") == 1                                         # ... and not run again

    # an uninterrupted run elsewhere gives the same rows and the same table
    clean_out, clean_results = tmp_path / "clean", tmp_path / "clean_results"
    clean = _paper(["--suite", str(suite_file), "--out", str(clean_out), "--results", str(clean_results), "-j", "2"])
    log, _ = clean.communicate(timeout=300)
    assert clean.returncode == 0, log
    for u in units:
        assert (unit_folder(out, u) / "episodes.jsonl").read_text() == (unit_folder(clean_out, u) / "episodes.jsonl").read_text()
    assert json.loads((results / "results.json").read_text()) == json.loads((clean_results / "results.json").read_text())
    table = (results / "results.md").read_text()
    assert BEGIN in table and END in table and "| crossroad_merge@25 | collision % |" in table


def _code() -> str:
    from moddec.suite import code_version
    return code_version()


def test_the_report_fills_what_is_done_says_what_is_missing_and_keeps_the_rest_of_results_md(tmp_path):
    suite = load_suite(_suite_file(tmp_path))
    out, results = tmp_path / "out", tmp_path / "docs"
    units = plan_units(suite, "c")
    rb = next(u for u in units if u.name == "eval/rule-based/crossroad_merge@25")
    folder = unit_folder(out, rb)
    folder.mkdir(parents=True)
    episode = {"scenario": "crossroad_merge@25", "reason": "success", "success": True, "collision": False,
               "time_taken": 36.0, "route_completion": 1.0, "mean_abs_accel": 0.4, "mean_abs_jerk": 0.5, "min_ttc": None}
    first = {**episode, "path": [[0.0, 0.0], [1.0, 0.0], [2.0, 0.5]], "path_stride": 10}
    (folder / "episodes.jsonl").write_text(json.dumps(first) + "\n" + json.dumps({**episode, "time_taken": 38.0}) + "\n")
    (out / "units").mkdir()
    (out / "units" / f"{rb.key}.json").write_text(json.dumps({"state": "done", "commit": "abc1234",
                                                              "finished": "2026-12-17T10:00:00Z"}))
    results.mkdir()
    (results / "results.md").write_text("# Results\n\nhand-written benchmarks\n")
    write_report(suite, units, out, results)
    rows = json.loads((results / "results.json").read_text())
    time_row = next(r for r in rows if r["metric"] == "time_taken")
    assert time_row == {"table": "tiny", "scenario": "crossroad_merge@25", "agent": "rule-based", "metric": "time_taken",
                        "mean": 37.0, "std": 0.0, "seeds": 1, "episodes": 2}
    assert {r["agent"] for r in rows} == {"rule-based"}          # the expert's evaluation is not done: no row
    text = (results / "results.md").read_text()
    assert text.startswith("# Results\n\nhand-written benchmarks\n") and "abc1234" in text
    assert "Not yet measured (evaluations not done), per agent: expert: not evaluated yet." in text
    assert (results / "paper" / "trajectories_crossroad_merge_25.png").stat().st_size > 0     # the paper's Fig. 4
    assert "(paper/trajectories_crossroad_merge_25.png)" in text
    write_report(suite, units, out, results)                      # the section is replaced, not appended again
    assert (results / "results.md").read_text().count(BEGIN) == 1


def test_differences_carry_a_bootstrap_interval_that_covers_what_was_planted():
    from moddec.suite import Experiment, _differences

    def runs(success_rate: float, jerk: float, seeds: int) -> list[list[dict]]:
        return [[{"success": i < 100 * success_rate, "collision": False, "time_taken": 40.0 + (i % 5),
                  "mean_abs_jerk": jerk + 0.01 * (i % 7)} for i in range(100)] for _ in range(seeds)]

    e = Experiment("t", "t", ("crossroad_merge@25",), {"lbm": (0, 1, 2)})
    pooled = {("crossroad_merge@25", "lbm"): runs(1.0, 1.0, 3), ("crossroad_merge@25", "rule-based"): runs(0.5, 0.5, 1)}
    rows = {r["metric"]: r for r in _differences(e, ["crossroad_merge@25"], pooled)}
    assert set(rows) == {"success", "collision", "time_taken", "mean_abs_jerk"}
    s = rows["success"]
    assert s["table"] == "t:lbm-minus" and s["agent"] == "rule-based" and s["mean"] == pytest.approx(50.0)
    assert 30.0 < s["ci_low"] < 50.0 < s["ci_high"] < 70.0                      # covers it, excludes no difference
    assert rows["collision"]["mean"] == 0.0 and rows["collision"]["ci_low"] == rows["collision"]["ci_high"] == 0.0
    assert rows["mean_abs_jerk"]["mean"] == pytest.approx(0.5) and rows["mean_abs_jerk"]["ci_low"] > 0.45
    again = {r["metric"]: r for r in _differences(e, ["crossroad_merge@25"], pooled)}
    assert again == rows                                                       # a fixed seed: the same report


CURVES = """
[defaults]
episodes = 2
[agents.lbm]
algo = "lbm"
[[experiments]]
name = "curves"
scenarios = ["crossroad_merge@25"]
curves = { every = 2, episodes = 5 }
fixed = ["expert"]
[experiments.train]
lbm = [0, 1]
"""


def _done(out: Path, u, **extra) -> Path:
    folder = unit_folder(out, u)
    folder.mkdir(parents=True)
    (out / "units").mkdir(exist_ok=True)
    (out / "units" / f"{u.key}.json").write_text(json.dumps({"state": "done", "commit": "abc1234",
                                                             "finished": "2026-12-17T10:00:00Z", **extra}))
    return folder


def test_learning_curves_give_the_steps_to_reach_the_experts_success_and_a_figure(tmp_path):
    suite = load_suite(_suite_file(tmp_path, CURVES))
    out, results = tmp_path / "out", tmp_path / "docs"
    units = plan_units(suite, "c")
    names = {u.name: u for u in units}
    assert set(names) == {"demos/crossroad_merge@25", "train/lbm/crossroad_merge@25/seed0/curve",
                          "train/lbm/crossroad_merge@25/seed1/curve", "eval/expert/crossroad_merge@25"}
    assert names["train/lbm/crossroad_merge@25/seed0/curve"].config["train"]["eval_every"] == 2
    folder = _done(out, names["eval/expert/crossroad_merge@25"])
    ep = {"scenario": "crossroad_merge@25", "reason": "success", "success": True, "collision": False, "time_taken": 35.0,
          "route_completion": 1.0, "mean_abs_accel": 0.5, "mean_abs_jerk": 1.9, "min_ttc": None}
    (folder / "episodes.jsonl").write_text((json.dumps(ep) + "\n") * 2)          # the expert succeeds: target 90 %
    for seed, curve in ((0, (0.2, 0.6, 0.9, 1.0)), (1, (0.4, 1.0, 1.0, 1.0))):
        folder = _done(out, names[f"train/lbm/crossroad_merge@25/seed{seed}/curve"])
        lines = ["iteration,env_steps,wall_s,eval_success_rate,eval_collision_rate,eval_jerk"]
        for k, success in enumerate(curve):     # an evaluation every second update
            lines += [f"{2 * k + 1},{(2 * k + 1) * 512},1.5,nan,nan,nan",      # as the trainer logs it
                      f"{2 * k + 2},{(2 * k + 2) * 512},1.5,{success},0,{3 - success}"]
        (folder / "metrics.csv").write_text("\n".join(lines) + "\n")
    write_report(suite, units, out, results)
    rows = json.loads((results / "results.json").read_text())
    reach = next(r for r in rows if r["metric"] == "steps_to_90pct_expert_success")
    # seed 0 first reaches 90 % at its third evaluation (update 6), seed 1 at its second (update 4)
    assert reach["target"] == 90.0 and reach["reached"] == 2 and reach["mean"] == pytest.approx((6 * 512 + 4 * 512) / 2)
    assert (results / "paper" / "curves_crossroad_merge_25.png").stat().st_size > 0
    assert "| crossroad_merge@25 | lbm | 90 |" in (results / "results.md").read_text()


def test_estimates_use_the_most_specific_rate_measured(tmp_path):
    from moddec.suite import DEFAULT_RATES, estimate_s, measured_rates

    suite = load_suite(_suite_file(tmp_path, CURVES.replace('curves = { every = 2, episodes = 5 }\n', '')))
    out = tmp_path / "out"
    units = {u.name: u for u in plan_units(suite, "c")}
    fresh = measured_rates(out, list(units.values()))
    train0, train1 = units["train/lbm/crossroad_merge@25/seed0"], units["train/lbm/crossroad_merge@25/seed1"]
    assert estimate_s(train1, fresh) == pytest.approx(train1.config["train"]["steps"] * DEFAULT_RATES["train"] + 120.0)
    _done(out, train0, wall_s=0.01 * train0.config["train"]["steps"])          # 0.01 s per step, measured
    _done(out, units["eval/expert/crossroad_merge@25"], wall_s=2 * 30.0)      # 30 s per expert episode
    rates = measured_rates(out, list(units.values()))
    assert rates["train:lbm:crossroad_merge@25"] == pytest.approx(0.01) and rates["eval:expert"] == pytest.approx(30.0)
    assert estimate_s(train1, rates) == pytest.approx(train1.config["train"]["steps"] * 0.01 + 120.0)
    lbm_eval = units["eval/lbm/crossroad_merge@25/crossroad_merge@25/seed1"]
    assert estimate_s(lbm_eval, rates) == pytest.approx(lbm_eval.config["episodes"] * 30.0)   # only the kind's rate


def test_each_sub_environment_gets_one_trajectory_figure_from_the_first_experiment_that_has_it(tmp_path):
    from moddec.suite import plot_trajectories

    text = TINY + '''
[[experiments]]
name = "again"
title = "The expert alone on the same sub-environment"
scenarios = ["crossroad_merge@25"]
fixed = ["expert"]
'''
    suite = load_suite(_suite_file(tmp_path, text))
    out = tmp_path / "out"
    units = plan_units(suite, "c")
    episode = {"scenario": "crossroad_merge@25", "reason": "success", "success": True, "collision": False,
               "path": [[0.0, 0.0], [1.0, 0.0], [2.0, 0.5]], "path_stride": 10}
    (out / "units").mkdir(parents=True)
    for u in units:   # both fixed agents' evaluations done
        folder = unit_folder(out, u)
        folder.mkdir(parents=True)
        (folder / "episodes.jsonl").write_text(json.dumps(episode) + "\n")
        (out / "units" / f"{u.key}.json").write_text(json.dumps({"state": "done"}))
    written = plot_trajectories(suite, units, out, tmp_path / "figures")
    # the second experiment (the expert alone) does not overwrite the first one's figure of both agents
    assert [p.name for p in written] == ["trajectories_crossroad_merge_25.png"]


def test_a_finished_runs_checkpoint_drops_the_discriminator_replay_and_keeps_the_rest(tmp_path):
    import torch

    from moddec.common.models.checkpoint import read_checkpoint_file, write_checkpoint_file
    from moddec.suite import _drop_replay

    path = tmp_path / "checkpoint.pt"
    policy = {"w": torch.arange(6, dtype=torch.float32)}
    write_checkpoint_file(path, {"obs_size": 3, "policy": policy,
                                 "policy_replay": [[torch.zeros(1000, 3), torch.zeros(1000, 2)]]})
    before = path.stat().st_size
    _drop_replay(path)
    state = read_checkpoint_file(path)
    assert "policy_replay" not in state and torch.equal(state["policy"]["w"], policy["w"]) and state["obs_size"] == 3
    assert path.stat().st_size < before - 1000 * 5 * 4
    _drop_replay(path)      # nothing to drop: left as it is
    assert read_checkpoint_file(path)["obs_size"] == 3


def test_the_reports_printed_command_re_creates_a_cells_episodes_and_code_reports_another_commits_units(tmp_path):
    suite_file = _suite_file(tmp_path, TINY.replace("episodes = 2", "episodes = 1")
                             .replace('fixed = ["rule-based", "expert"]', 'fixed = ["rule-based"]'))
    out, results = tmp_path / "out", tmp_path / "results"
    run = subprocess.run([sys.executable, "-m", "moddec", "paper", "--suite", str(suite_file), "--out", str(out),
                          "--results", str(results), "-j", "1"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    text = (results / "results.md").read_text()
    line = next(x for x in text.splitlines() if x.startswith("eval/rule-based/crossroad_merge@25: "))
    command = line.split(": ", 1)[1]
    unit = next(u for u in plan_units(load_suite(suite_file), _code()) if u.name == "eval/rule-based/crossroad_merge@25")
    assert command == ("moddec evaluate -a rule-based -s crossroad_merge@25 -n 1 --seed 500000 "
                       f"--out outputs/recreated/{unit.key}")
    again = subprocess.run([sys.executable, "-m", *shlex.split(command)], capture_output=True, text=True, timeout=300,
                           cwd=tmp_path)
    assert again.returncode == 0, again.stdout + again.stderr
    suite_row = json.loads((unit_folder(out, unit) / "episodes.jsonl").read_text().splitlines()[0])
    cli_row = json.loads((tmp_path / "outputs" / "recreated" / unit.key / "episodes.jsonl").read_text().splitlines()[0])
    shared = set(suite_row) & set(cli_row)
    assert {"time_taken", "mean_abs_jerk", "ticks", "reason", "min_ttc"} <= shared
    assert {k: suite_row[k] for k in shared} == {k: cli_row[k] for k in shared}

    # the report of these units from a checkout whose code differs: --code names the units' version
    state = read_state(out, unit)
    elsewhere = tmp_path / "elsewhere"
    report = subprocess.run([sys.executable, "-m", "moddec", "paper", "--suite", str(suite_file), "--out", str(out),
                             "--results", str(elsewhere), "--report", "--code", state["code"]],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    assert json.loads((elsewhere / "results.json").read_text()) == json.loads((results / "results.json").read_text())
    other = subprocess.run([sys.executable, "-m", "moddec", "paper", "--suite", str(suite_file), "--out", str(out),
                            "--results", str(elsewhere), "--report", "--code", "0000000000000000"],
                           capture_output=True, text=True, timeout=120)
    assert other.returncode == 0 and json.loads((elsewhere / "results.json").read_text()) == []
    refused = subprocess.run([sys.executable, "-m", "moddec", "paper", "--suite", str(suite_file), "--out", str(out),
                              "--code", state["code"]], capture_output=True, text=True, timeout=120)
    assert refused.returncode != 0 and "--code is for --report and --status only" in refused.stdout + refused.stderr


def _suite_in_a_thread(units, out: Path):
    """``run_suite`` (one worker) in a thread of this process, as a second suite process would run
    beside whatever the test does; its log lines, and "failed" once per failed unit."""
    import threading

    from moddec.suite import run_suite
    log: list[str] = []
    worker = threading.Thread(target=lambda: log.extend(["failed"] * len(run_suite(units, out, 1, echo=log.append))))
    worker.start()
    return worker, log


def _wait_for_state(out: Path, u, state: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while read_state(out, u).get("state") != state:
        assert time.monotonic() < deadline, f"{u.name} never reached {state}"
        time.sleep(0.05)


def test_a_unit_another_suite_process_finished_meanwhile_is_not_run_again(tmp_path):
    from moddec.suite import _write_state
    suite = load_suite(_suite_file(tmp_path, TINY.replace("episodes = 2", "episodes = 1")))
    out = tmp_path / "out"
    first, second = plan_units(suite, _code())
    worker, log = _suite_in_a_thread([first, second], out)
    _wait_for_state(out, first, "running")
    folder = unit_folder(out, second)          # another process finishes the second unit meanwhile
    folder.mkdir(parents=True)
    (folder / "episodes.jsonl").write_text('{"planted": true}\n')
    _write_state(out, second, state="done", pid=None, wall_s=1.0)
    worker.join(180)
    assert not worker.is_alive() and "failed" not in log, log
    assert f"done {second.name} already" in log and not any(x.startswith(f"started {second.name}") for x in log)
    assert (folder / "episodes.jsonl").read_text() == '{"planted": true}\n'
    assert read_state(out, first)["state"] == "done"


def test_a_unit_another_live_process_runs_is_left_to_it_and_a_foreign_hosts_running_unit_is_interrupted(tmp_path):
    import socket

    from moddec.suite import _write_state, unit_status
    suite = load_suite(_suite_file(tmp_path, TINY.replace("episodes = 2", "episodes = 1")))
    out = tmp_path / "out"
    first, second = plan_units(suite, _code())
    _write_state(out, second, state="running", pid=os.getpid(), host="another-machine")
    assert unit_status(out, second) == "interrupted"          # its pid means nothing on this host
    _write_state(out, second, state="running", pid=os.getpid(), host=socket.gethostname())
    assert unit_status(out, second) == "running"               # this (live) process works on it
    worker, log = _suite_in_a_thread([first, second], out)
    _wait_for_state(out, first, "done")
    time.sleep(6.0)
    assert worker.is_alive() and not any(x.startswith(f"started {second.name}") for x in log), log   # it waits
    folder = unit_folder(out, second)
    folder.mkdir(parents=True)
    (folder / "episodes.jsonl").write_text('{"planted": true}\n')
    _write_state(out, second, state="done", pid=None)          # the other process finishes it
    worker.join(60)
    assert not worker.is_alive() and "failed" not in log and f"done {second.name} already" in log, log
