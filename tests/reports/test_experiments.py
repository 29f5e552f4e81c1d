"""The paper's experiments live in ``experiments`` (``python -m experiments.run``); ``reports.paper`` only renders them."""

from __future__ import annotations

import ast
import inspect
import json
import os
import re

import pytest

from experiments import paper, schedule
from reports import paper as report
from tests.helpers import ROOT

UNITS = ("pendulum", "pendulum_roa", "pendulum_growth", "pendulum_certified", "car", "uav", "cost", "pendulum_sweep", "uav_sweep")


#: the runner of each unit (experiments.paper)
RUNNER_OF = {"pendulum": "run_pendulum", "pendulum_roa": "run_pendulum_roa", "pendulum_growth": "run_growth",
             "pendulum_certified": "run_certified", "car": "run_adaptation", "uav": "run_adaptation", "cost": "run_cost",
             "pendulum_sweep": "run_sweep", "uav_sweep": "run_sweep"}


def test_the_units_are_experiments_not_reports():
    """Every unit a run plans (``--system all``, quick or not) has its runner and its expected time,
    every runner is planned; each is a function ``(unit, cache)`` of experiments.paper that the
    scheduler calls, and none of them (nor their helpers) is in reports.paper."""
    planned = {q: [u.system for u in schedule.plan("all", [0, 1], q)] for q in (True, False)}
    for quick, units in planned.items():
        assert set(units) == set(UNITS) == set(paper.RUNNERS) == set(paper.EXPECTED[quick]), quick
        for later, earlier in paper.NEEDS.items():  # a unit that reads another's outputs is planned after it
            assert units.index(earlier) < units.index(later), (later, earlier)
    assert {name: fn.__name__ for name, fn in paper.RUNNERS.items()} == RUNNER_OF
    for fn in paper.RUNNERS.values():
        assert fn.__module__ == "experiments.paper" and getattr(paper, fn.__name__) is fn
        assert list(inspect.signature(fn).parameters) == ["unit", "cache"], fn.__name__
    assert schedule.RUNNERS is paper.RUNNERS  # the table the workers dispatch on
    for name in (*RUNNER_OF.values(), "uav_shift", "_certify"):
        assert not hasattr(report, name), name
    tree = ast.parse((ROOT / "reports" / "paper.py").read_text())
    defined = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    assert not [n for n in defined if n.startswith("run_")] and "Unit" not in defined
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not imported & {"concurrent.futures", "multiprocessing", "hashlib", "train"}, imported


@pytest.mark.slow
def test_a_quick_unit_runs_to_the_entry_the_report_renders(tmp_path):
    """The quick cost unit through the scheduler (a fresh worker process, its runner, the cache): its
    entry holds what the runner measured, is reused as it is, and the report's table shows its rows."""
    from reports.html import num

    unit = schedule.Unit("cost", None, True)
    lines = []
    entry = schedule.run_units([unit], tmp_path, 1, False, lines.append)["cost"]
    assert entry["key"] == schedule.unit_key(unit) and entry["unit"] == {"system": "cost", "seed": None, "quick": True}
    res = entry["result"]
    assert res["samples"] == 500 and [r["K"] for r in res["rows"]] == [1, 2]  # the quick unit's K
    for r in res["rows"]:
        for m in ("reptile", "maml"):
            assert r[m]["method"] == m and r[m]["K"] == r["K"] and r[m]["seconds"] > 0 and r[m]["peak_mib"] > 0
        assert r["time_ratio"] == r["maml"]["seconds"] / r["reptile"]["seconds"]
    assert schedule.load_entry(tmp_path, unit) == entry
    assert schedule.run_units([unit], tmp_path, 1, False, lines.append)["cost"] == entry and "1 cached, 0 to compute" in lines[-1]
    page = report.section_cost(entry)
    cells = [[c.strip() for c in re.findall(r"<td[^>]*>(.*?)</td>", row)] for row in re.findall(r"<tr>(.*?)</tr>", page, re.S)]
    assert [row[:2] for row in cells if row] == [[num(r["K"]), num(r["reptile"]["peak_mib"])] for r in res["rows"]]


def test_the_cost_measurement_is_train_cost():
    from train import cost

    assert callable(cost.measure) and callable(cost.compare) and callable(cost.measure_here)


def test_cache_keys_of_the_committed_run_are_unchanged():
    """unit_key is the same function of the same inputs (units whose settings are constants here)."""
    cache = ROOT / "results" / "paper" / "cache"
    for name, unit in (("cost", schedule.Unit("cost", None, False)), ("pendulum_roa_s0", schedule.Unit("pendulum_roa", 0, False))):
        assert schedule.unit_key(unit) == json.loads((cache / f"{name}.json").read_text())["key"], name


def test_plan_of_a_quick_pendulum_run():
    units = schedule.plan("pendulum", [0], True)
    assert [u.name for u in units] == ["pendulum_s0", "pendulum_roa_s0", "pendulum_growth_s0", "pendulum_certified_s0",
                                     "pendulum_sweep_s0"]
    assert [u.name for u in schedule.plan("uav", [0, 1], True)] == ["uav_s0", "uav_s1", "uav_sweep_s0", "uav_sweep_s1"]
    assert schedule.plan("all", [0, 1], False)[-1] == schedule.Unit("cost", None, False)


def test_cache_reuses_and_invalidates(tmp_path):
    """An entry is reused only while its settings and every source file it ran are unchanged."""
    unit = schedule.Unit("cost", None, True)
    cache = tmp_path / "cache"
    cache.mkdir()
    entry = {"unit": {"system": "cost", "seed": None, "quick": True}, "key": schedule.unit_key(unit), "finished": "t",
             "sources": schedule.tree_sources(("train",)), "seconds": 1.0, "result": {}}
    (cache / "cost.json").write_text(json.dumps(entry))
    assert schedule.load_entry(cache, unit) is not None
    stale = {**entry, "sources": {**entry["sources"], "train/learn.py": "0" * 16}}
    (cache / "cost.json").write_text(json.dumps(stale))
    assert schedule.load_entry(cache, unit) is None
    edited = {**entry, "sources": {**entry["sources"], "train/learn.py": None}}  # edited while it ran
    (cache / "cost.json").write_text(json.dumps(edited))
    assert schedule.load_entry(cache, unit) is None
    (cache / "cost.json").write_text(json.dumps({**entry, "key": "other settings"}))
    assert schedule.load_entry(cache, unit) is None


@pytest.mark.parametrize("system, key, scale", [("pendulum", "success_rate", 100.0), ("car", "tracking_error", 1.0),
                                                ("uav", "success_rate", 100.0)])
def test_the_report_reads_each_plants_metric(system, key, scale):
    assert report.metric(system)[::2] == (key, scale)


def test_the_plants_own_metric_wins(monkeypatch):
    class Plant:
        metric, metric_label = "tracking_error", "lateral error (m)"

    monkeypatch.setattr(report.systems, "get", lambda name: Plant())
    assert report.metric("uav") == ("tracking_error", "lateral error (m)", 1.0)


def test_jobs_zero_means_every_core(monkeypatch, tmp_path):
    seen = []

    def run_units(units, cache, jobs, force, log, **kw):
        seen.append(jobs)
        return {}

    from experiments import run as paper_run

    monkeypatch.setattr(paper_run.schedule, "run_units", run_units)
    monkeypatch.setattr(paper_run, "render", lambda entries, line, wall, out: out / "report.html")
    assert paper_run.main(["--quick", "--jobs", "0", "--out", str(tmp_path / "p")]) == 0
    assert seen == [os.cpu_count() or 1]
