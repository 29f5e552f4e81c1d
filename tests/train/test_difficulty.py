"""Difficulty sweeps (train.difficulty): the plant's actuator-limit option, the default-level rule,
the sweep's plan and CLI, and one tiny sweep end to end."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import pytest
import torch

import systems
from train import difficulty, experiments, learn, metrics
from train.settings import for_system, quick

torch.set_num_threads(1)


# ----------------------------------------------------------------------------- the plant option


def test_input_limits_option_changes_only_the_limits():
    p = systems.get("pendulum")
    weak = p.with_input_limits([-25.0], [25.0])
    assert weak is not p and float(p.u_high[0]) == 50.0  # the default plant is untouched
    assert weak.u_low.tolist() == [-25.0] and weak.u_high.tolist() == [25.0]
    for f in dataclasses.fields(p):
        if f.name not in ("u_low", "u_high"):
            assert getattr(weak, f.name) is getattr(p, f.name), f.name
    assert weak.saturate(torch.tensor([[40.0], [-40.0], [3.0]], dtype=torch.float64)).flatten().tolist() == [25.0, -25.0, 3.0]
    # the rollout clips to the new limit: a policy asking for 40 N m gets 25
    r = weak.rollout(lambda x: torch.full((*x.shape[:-1], 1), 40.0, dtype=x.dtype), torch.zeros(1, 2, dtype=torch.float64),
                     p.params.nominal, horizon=3)
    assert r.u.max().item() == 25.0
    u = systems.get("uav")
    one_side = u.with_input_limits(u_high=[0.1] * 4)
    assert one_side.u_low.tolist() == [0.0] * 4 and one_side.u_high.tolist() == [0.1] * 4
    assert systems.get("uav").u_high.tolist() == [0.16] * 4


@pytest.mark.parametrize("lo, hi", [([-1.0], [-2.0]), ([-1.0, 0.0], [1.0, 1.0]), ([-math.inf], [1.0]), ([1.0], [1.0])])
def test_input_limits_option_rejects_bad_limits(lo, hi):
    with pytest.raises(ValueError):
        systems.get("pendulum").with_input_limits(lo, hi)


# ----------------------------------------------------------------------------- the rule


def test_rule_is_the_hardest_level_before_the_first_failure():
    assert difficulty.rule_level([50, 40, 30, 20], [1.0, 1.0, 1.0, 0.5]) == 30
    assert difficulty.rule_level([50, 40, 30, 20], [1.0, 0.99, 1.0, 1.0]) == 50  # a later success does not count
    assert difficulty.rule_level([1.5, 2.0], [1.0, 1.0]) == 2.0
    assert difficulty.rule_level([1.5, 2.0], [0.9, 1.0]) is None
    with pytest.raises(ValueError):
        difficulty.rule_level([1.0, 2.0], [1.0])


@pytest.mark.slow
def test_rule_on_the_pendulums_torque_limit():
    """From LQR alone: at the OOD plant (3, 1, 1) holding theta = 2 rad needs m g L sin 2 = 26.8 N m,
    so 25 N m cannot succeed from the grid's corners, and LQR at the true xi succeeds at 50 and 30."""
    ax = dataclasses.replace(difficulty.AXES["pendulum"][0], fine=(30.0, 25.0))
    assert ax.name == "torque"
    r = difficulty.lqr_rule(ax, grid=5)
    assert r["fine"][0]["lqr_true"] == 1.0 and r["fine"][1]["lqr_true"] < 1.0
    assert 3.0 * 9.81 * math.sin(2.0) > 25.0
    assert r["default"] == 30.0


def test_tasks_of_each_axis():
    pend, uav = (difficulty.AXES[s] for s in ("pendulum", "uav"))
    t = difficulty.task(pend[0], 27.0, grid=3)
    assert t.plant.u_high.tolist() == [27.0] and t.xi.tolist() == [3.0, 1.0, 1.0] and t.x0.shape == (9, 2)
    t = difficulty.task(pend[1], 5.0, grid=3)
    assert t.plant.u_high.tolist() == [50.0] and t.xi.tolist() == [5.0, 1.0, 1.0]
    t = difficulty.task(uav[0], 2.0)
    assert torch.allclose(t.xi, 2.0 * systems.get("uav").params.nominal)
    assert torch.equal(t.x0, metrics.evaluation_states(systems.get("uav")))  # the protocol's states at half the box
    t = difficulty.task(uav[1], 1.0)
    assert torch.allclose(t.x0, 2.0 * metrics.evaluation_states(systems.get("uav")))  # the whole box, same draws
    assert difficulty.task(pend[0], 50.0).adapt_key() == difficulty.task(pend[1], 3.0).adapt_key()  # one shared run
    assert difficulty.ordered(pend[0], {27.0, 50.0, 30.0}) == [50.0, 30.0, 27.0]  # easy to hard
    assert difficulty.ordered(uav[0], {2.4, 1.5}) == [1.5, 2.4]


# ----------------------------------------------------------------------------- learning


@pytest.fixture(scope="module")
def tiny_meta():
    st = quick(for_system("pendulum", seed=0))
    st.reptile = dataclasses.replace(st.reptile, meta_iterations=1)
    return learn.meta_train(st)


def test_adapt_curve_at_the_protocols_limit_is_learn_adapt(tiny_meta):
    """The sweep adapts exactly as ``learn.adapt`` does, and at k = 0 runs the start itself."""
    p = systems.get("pendulum")
    xi = p.params.ood["ood"]
    got = difficulty.adapt_curve(tiny_meta, p, xi, (0, 2), seed=3, evaluate=lambda pi: pi)
    ref = learn.adapt(tiny_meta, xi, 2, seed=3)
    x = torch.randn(50, 2)
    assert torch.equal(got[2](x), ref.pi(x))
    fam, _ = learn.family_of(tiny_meta)
    assert torch.equal(got[0](x), fam.module("pi", learn.theta_of(fam, tiny_meta)["pi"], p.u_eq(xi))(x))


def test_adapt_curve_on_a_weaker_actuator(tiny_meta):
    """The same start at k = 0 (the networks keep their output scale), different data after it."""
    p = systems.get("pendulum")
    weak = p.with_input_limits([-5.0], [5.0])
    xi = p.params.ood["ood"]
    strong = difficulty.adapt_curve(tiny_meta, p, xi, (0, 1), seed=0, evaluate=lambda pi: pi)
    got = difficulty.adapt_curve(tiny_meta, weak, xi, (0, 1), seed=0, evaluate=lambda pi: pi)
    x = torch.randn(50, 2) * 3
    assert torch.equal(got[0](x), strong[0](x))
    assert not torch.equal(got[1](x), strong[1](x))
    assert float(got[0](x).detach().abs().max()) > 5.0  # the controller may ask for more; the plant clips it


@pytest.mark.slow
def test_tiny_sweep_end_to_end(tiny_meta, monkeypatch):
    s = difficulty.SweepSettings(system="pendulum", steps=(0, 1), levels={"torque": (50.0,), "mass": (3.0,)}, quick=True,
                                 meta_iterations=1, grid=3)
    difficulty.check_settings(s)
    calls = []
    real = learn.meta_train
    monkeypatch.setattr(learn, "meta_train", lambda st: calls.append(st) or real(st))
    assert difficulty.levels_of(s, {"torque": 30.0, "mass": None}) == {"torque": [50.0, 30.0], "mass": [3.0]}
    out = difficulty.sweep_seed(0, s, {"torque": 50.0, "mass": 3.0})
    assert calls and calls[0].reptile.meta_iterations == 1 and len(calls) == 1  # one meta-checkpoint for every level
    torque = out["axes"]["torque"]
    assert [r["level"] for r in torque["rows"]] == [50.0]
    for row in torque["rows"] + out["axes"]["mass"]["rows"]:
        for m in difficulty.METHODS:
            assert sorted(row[m]) == [0, 1]
            for f in row[m].values():
                assert 0.0 <= f["success_rate"] <= 1.0 and f["not_converged"] in range(10)
    # torque 50 and mass 3 are the same task: the same numbers
    assert out["axes"]["mass"]["rows"][0]["reptile"] == torque["rows"][0]["reptile"]
    # LQR on the task's plant: the true-xi LQR at 50 N m succeeds from the 3 x 3 grid
    assert torque["rows"][0]["lqr_true"]["success_rate"] == 1.0
    text = difficulty.summarise({"rules": {"torque": {"default": 50.0, "fine": [], "rule": difficulty.RULE},
                                           "mass": {"default": 3.0, "fine": [], "rule": difficulty.RULE}},
                                 "seeds": [json.loads(json.dumps(out))]})
    assert "<- default" in text and "level 50" in text
    from reports import difficulty as rd

    header, rows = rd.default_rows({"rules": {"torque": {"default": 50.0}}, "seeds": [out]}, "torque")
    assert header == ["method", "k = 0", "k = 1"] and len(rows) == 5
    # the paper's rendering of per-seed units (each holds the rule and its seed)
    from reports.html import pyplot

    rules = {"torque": {"default": 50.0, "fine": [], "rule": difficulty.RULE}, "mass": {"default": 3.0, "fine": [], "rule": difficulty.RULE}}
    html = rd.section(rd.merge([{"rules": rules, "seed": out}, {"rules": rules, "seed": {**out, "seed": 1}}]), pyplot())
    assert difficulty.RULE in html and html.count("data:image/png;base64") == 2 and "Seeds [0, 1]" in html


def test_report_cli_refuses_a_file_that_is_not_a_sweep(tmp_path, capsys):
    from reports import difficulty as rd

    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"table2": []}))
    assert rd.main([str(bad), "--out", str(tmp_path)]) == 2
    assert "not a difficulty sweep" in capsys.readouterr().err
    assert rd.main([str(bad), "--out", str(tmp_path / "nofolder")]) == 2


# ----------------------------------------------------------------------------- CLI


@pytest.mark.parametrize("extra, word", [
    (["--levels", "speed=1,2"], "unknown axis"),
    (["--levels", "torque=-5"], "torque"),
    (["--levels", "torque=ten"], "numbers"),
    (["--levels", "torque"], "AXIS=V"),
    (["--meta-iterations", "-1"], "meta_iterations"),
    (["--set", "dlearning.d_steps=-3"], "d_steps"),
    (["--set", "nosuch.key=1"], "nosuch"),
    (["--steps", "0"], "--steps"),
])
def test_sweep_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, word):
    out = tmp_path / "s.json"
    assert experiments.main(["sweep-pendulum", "--quick", "--seeds", "0", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and word in err, err
    assert not out.exists()


@pytest.mark.slow
def test_sweep_bad_input_from_the_shell(tmp_path):
    """The real command: one line, exit 2, no traceback, nothing written (a box level beyond the box)."""
    r = subprocess.run([sys.executable, "-m", "train.experiments", "sweep-uav", "--quick", "--levels", "box=1.5",
                        "--out", str(tmp_path / "s.json")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "box" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "s.json").exists()


def test_sweep_settings_from_the_command_line():
    args = experiments.build_parser().parse_args(["sweep-uav", "--levels", "factor=1.5,2", "box=0.5", "--steps", "3", "1",
                                                 "--meta-iterations", "4", "--out", "x.json"])
    s = experiments.sweep_settings(args)
    assert s.system == "uav" and s.steps == (0, 1, 3) and s.meta_iterations == 4
    assert s.levels == {"factor": (1.5, 2.0), "box": (0.5,)}
    assert [a.levels for a in s.axes()] == [(1.5, 2.0), (0.5,)]
    default = experiments.sweep_settings(experiments.build_parser().parse_args(["sweep-pendulum", "--out", "x.json"]))
    assert default.steps == (0, 1, 2, 5, 10) and default.meta_iterations is None
    assert [a.name for a in default.axes()] == ["torque", "mass"]


def test_skip_rule_needs_every_axis_and_rules_from_checks_the_grid(tmp_path, capsys):
    out = str(tmp_path / "s.json")
    assert experiments.main(["sweep-pendulum", "--quick", "--skip-rule", "--levels", "torque=50", "--out", out]) == 2
    assert "mass" in capsys.readouterr().err
    other = tmp_path / "rules.json"
    other.write_text(json.dumps({"rules": {"torque": {"fine": [{"level": 50.0}], "default": 50.0}}}))
    assert experiments.main(["sweep-pendulum", "--quick", "--rules-from", str(other), "--out", out]) == 2
    assert "fine grid differs" in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


@pytest.mark.slow
def test_summary_merges_a_rule_file_and_a_seeds_file(tmp_path, tiny_meta, monkeypatch):
    """--rules-only and --skip-rule runs combine into one sweep file (the rule from one, the seeds from the other)."""
    s = difficulty.SweepSettings(system="pendulum", steps=(0, 1), levels={"torque": (50.0,), "mass": (3.0,)}, quick=True,
                                 meta_iterations=1, grid=3)
    monkeypatch.setattr(learn, "meta_train", lambda st: tiny_meta)
    seed = difficulty.sweep_seed(0, s, {})
    rules = {name: {"axis": name, "rule": difficulty.RULE, "default": level, "fine": [{"level": level, "lqr_true": 1.0}]}
             for name, level in (("torque", 50.0), ("mass", 3.0))}
    settings = dataclasses.asdict(s)
    (tmp_path / "rules.json").write_text(json.dumps({"settings": settings, "rules": rules, "seeds": []}))
    (tmp_path / "seeds.json").write_text(json.dumps({"settings": settings, "rules": {}, "seeds": [seed, {**seed, "seed": 1}]}))
    merged = tmp_path / "sweep.json"
    assert experiments.main(["summary", "--inputs", str(tmp_path / "rules.json"), str(tmp_path / "seeds.json"), "--out", str(merged)]) == 0
    data = json.loads(merged.read_text())
    assert data["rules"] == rules and [r["seed"] for r in data["seeds"]] == [0, 1]
    assert "<- default" in (tmp_path / "sweep_summary.txt").read_text()
    assert experiments.main(["summary", "--inputs", str(tmp_path / "seeds.json")]) == 2  # seeds without a rule
