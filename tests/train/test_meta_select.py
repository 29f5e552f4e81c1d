"""Meta-validation selection (reptile.select_*): the meta checkpoint is the meta-iterate Theta_i,
i = 0 (the regressed start) .. M, of lowest score on held-out tasks from the training distribution;
the test plants are never rolled out, and the training trajectory is the one without selection."""

from __future__ import annotations

import dataclasses
import io
import json

import pytest
import torch

import systems
from systems._base import System
from train import learn, metrics
from train.settings import SettingsError, TrainSettings, apply_overrides, for_system, quick


def _tiny(select_tasks=2, meta_iterations=3, seed=0):
    """The quick pendulum, smaller still, with the selection on (2 tasks, 6 states, 60 RK4 steps)."""
    s = quick(TrainSettings(system="pendulum", seed=seed))
    s.dlearning = dataclasses.replace(s.dlearning, samples=64, policy_samples=32, v_steps=5, d_steps=5, pi_steps=5)
    s.reptile = dataclasses.replace(s.reptile, tasks=2, meta_iterations=meta_iterations, select_tasks=select_tasks,
                                    select_states=6, select_horizon=60)
    s.pretrain_steps = 50
    return s


def _copy(theta):
    return {n: {k: v.detach().clone() for k, v in d.items()} for n, d in theta.items()}


def _train(settings, state=None):
    """meta_train, returning (checkpoint, [Theta_0, Theta_1, ..]) with Theta_0 the start."""
    _, start = learn.initial_state(settings)
    iterates = [_copy(start.theta)]
    ckpt = learn.meta_train(settings, state=state, on_unit=lambda st, _r: iterates.append(_copy(st.theta)))
    return ckpt, iterates


def _assert_theta(ckpt, theta):
    got = learn.theta_of(learn.family_of(ckpt)[0], ckpt)
    for net in theta:
        for k, v in theta[net].items():
            torch.testing.assert_close(got[net][k], v, rtol=0, atol=0)


def test_the_checkpoint_is_the_iterate_of_lowest_validation_score():
    settings = _tiny()
    ckpt, iterates = _train(settings)
    fam = learn.Family(systems.get("pendulum"), settings.nets, seed=0)
    val = learn.Validation.of(fam.system, settings)
    scores = [val.score(fam, th["pi"]) for th in iterates]
    sel = ckpt.meta["selection"]
    assert sel["start_score"] == list(scores[0])
    assert [r["validation_score"] for r in ckpt.meta["history"]] == [list(s) for s in scores[1:]]
    best = min(range(len(scores)), key=lambda i: (scores[i], i))  # the first of the lowest
    assert sel["unit"] == best and sel["score"] == list(scores[best])
    _assert_theta(ckpt, iterates[best])


def test_a_later_iterate_replaces_the_kept_one_only_when_strictly_lower(monkeypatch):
    """Scores 0.5 (the start), 0.3, 0.3, 0.9 by design: iterate 1 is kept (the tie at 2 does not replace it)."""
    designed = iter([(0.5, 0.0), (0.3, 0.0), (0.3, 0.0), (0.9, 0.0)])
    monkeypatch.setattr(learn.Validation, "score", lambda self, fam, pi: next(designed))
    ckpt, iterates = _train(_tiny())
    assert ckpt.meta["selection"]["unit"] == 1
    _assert_theta(ckpt, iterates[1])
    assert not torch.equal(iterates[1]["pi"]["g.0.weight"], iterates[3]["pi"]["g.0.weight"])


def test_the_regressed_start_is_kept_when_no_iterate_beats_it(monkeypatch):
    designed = iter([(0.1, 0.0), (0.2, 0.0), (float("inf"), 0.0), (0.1, 0.0)])
    monkeypatch.setattr(learn.Validation, "score", lambda self, fam, pi: next(designed))
    ckpt, iterates = _train(_tiny())
    assert ckpt.meta["selection"]["unit"] == 0
    _assert_theta(ckpt, iterates[0])


def test_selection_rolls_out_only_validation_tasks_of_the_training_box(monkeypatch):
    """Every rollout during meta-training is on the validation tasks xi ~ p(Xi): none is a test plant."""
    settings = _tiny()
    sysm = systems.get("pendulum")
    seen = []
    original = System.rollout

    def spy(self, policy, x0, xi, *args, **kw):
        seen.append(torch.as_tensor(xi).reshape(-1, self.params.dim).clone())
        return original(self, policy, x0, xi, *args, **kw)

    monkeypatch.setattr(System, "rollout", spy)
    learn.meta_train(settings)
    val = learn.Validation.of(sysm, settings)
    assert len(seen) == settings.reptile.meta_iterations + 1  # the start and each iterate, once
    lo, hi = sysm.params.low, sysm.params.high
    for xis in seen:
        torch.testing.assert_close(xis, val.xis, rtol=0, atol=0)
        assert bool(((xis >= lo) & (xis <= hi)).all())
        for test_xi in sysm.params.ood.values():
            assert not bool((xis == test_xi).all(-1).any())
    # drawn from the validation generator: p(Xi)'s sampler at seed + SELECT_SEED_OFFSET
    gen = torch.Generator().manual_seed(settings.seed + learn.SELECT_SEED_OFFSET)
    torch.testing.assert_close(val.xis, sysm.params.sample(settings.reptile.select_tasks, gen), rtol=0, atol=0)


@pytest.mark.slow
def test_selection_leaves_the_training_trajectory_unchanged_and_resumes_exactly():
    on, iterates_on = _train(_tiny())
    off, iterates_off = _train(_tiny(select_tasks=0))
    assert "selection" not in off.meta
    for a, b in zip(iterates_on, iterates_off, strict=True):
        for net in a:
            for k in a[net]:
                torch.testing.assert_close(a[net][k], b[net][k], rtol=0, atol=0)
    _assert_theta(off, iterates_off[-1])  # off: the last iterate, as before the selection existed
    # two units, a resume payload round trip, then the rest: the same selection and checkpoint
    settings = _tiny()
    part = dataclasses.replace(settings, reptile=dataclasses.replace(settings.reptile, meta_iterations=2))
    _, state = learn.initial_state(part)
    learn.meta_train(part, state=state)
    buffer = io.BytesIO()
    torch.save(state.to_payload(), buffer)  # as train.run's resume file holds it
    buffer.seek(0)
    resumed = learn.RunState.from_payload(torch.load(buffer, weights_only=True))
    again = learn.meta_train(settings, state=resumed)
    assert again.meta["selection"] == on.meta["selection"]
    _assert_theta(again, learn.theta_of(learn.family_of(on)[0], on))


def test_the_batched_score_is_metrics_evaluate_per_task():
    """The car's score is the mean tracking error of metrics.evaluate's runs on each task; the
    pendulum's (no plant metric) the share of runs not settled, then their mean settle step."""
    for name in ("car", "pendulum"):
        sysm = systems.get(name)
        settings = apply_overrides(TrainSettings(system=name, seed=3),
                                   ["reptile.select_tasks=3", "reptile.select_states=5", "reptile.select_horizon=40"])
        fam = learn.Family(sysm, settings.nets, seed=3)
        theta_pi = fam.initial_theta()["pi"]
        val = learn.Validation.of(sysm, settings)
        assert val.xis.shape == (3, sysm.params.dim) and val.x0.shape == (5, sysm.n_x)
        assert bool((val.x0.abs() <= 0.5 * sysm.box[1]).all())
        runs = [metrics.evaluate(sysm, fam.module("pi", theta_pi, sysm.u_eq(xi)), xi, val.x0, 40) for xi in val.xis]
        got = val.score(fam, theta_pi)
        stacked = {k: v.unsqueeze(0).expand(3, *v.shape) for k, v in theta_pi.items()}
        assert val.score(fam, stacked, per_task=True) == pytest.approx(got, rel=1e-6)  # the same pi on every task
        if sysm.metric_fn is not None:
            expected = sum(sum(ev.tracking_error) for ev in runs) / 15
            assert got[0] == pytest.approx(expected, rel=1e-6) and got[1] == 0.0
            # per task: task j under its own pi_j (pi_b: the output layer times 3)
            last = [k for k in theta_pi if k.endswith("weight")][-1]
            pi_b = {k: v * 3.0 if k == last else v for k, v in theta_pi.items()}
            own = [theta_pi, pi_b, theta_pi]
            stacked = {k: torch.stack([p[k] for p in own]) for k in theta_pi}
            each = [metrics.evaluate(sysm, fam.module("pi", p, sysm.u_eq(xi)), xi, val.x0, 40) for p, xi in zip(own, val.xis)]
            want = sum(sum(ev.tracking_error) for ev in each) / 15
            assert want != pytest.approx(expected, rel=1e-3)
            assert val.score(fam, stacked, per_task=True)[0] == pytest.approx(want, rel=1e-6)
        else:
            settled = [s for ev in runs for s in ev.settle if s is not None]
            assert got[0] == pytest.approx(1 - len(settled) / 15)
            assert got[1] == (sum(settled) / len(settled) if settled else float("inf"))


def test_the_selection_settings_are_checked():
    s = apply_overrides(TrainSettings(), ["reptile.select_tasks=0"])
    assert s.reptile.select_tasks == 0
    assert TrainSettings().reptile.select_tasks == 8  # on by default (the README's rule)
    for bad in ("reptile.select_tasks=-1", "reptile.select_states=0", "reptile.select_scale=1.5", "reptile.select_horizon=2.5"):
        with pytest.raises(SettingsError, match="select_"):
            apply_overrides(TrainSettings(), [bad])


@pytest.mark.slow
def test_selection_on_saved_iterates_is_the_one_meta_train_makes(tmp_path):
    """benchmarks/meta_iterates.py saves Theta_0..Theta_M; reptile_attempts.from_iterates scores and
    selects them after the fact: the same scores and the same iterate as meta_train in the run."""
    from benchmarks import meta_iterates, reptile_attempts

    overrides = ["dlearning.samples=64", "dlearning.policy_samples=32", "dlearning.v_steps=5", "dlearning.d_steps=5",
                 "dlearning.pi_steps=5", "reptile.tasks=2", "reptile.meta_iterations=3", "reptile.select_tasks=2",
                 "reptile.select_states=6", "reptile.select_horizon=60", "pretrain_steps=50",
                 "nets.v_hidden=16,16", "nets.d_hidden=16,16", "nets.pi_hidden=16", "nets.v_features=8"]
    meta_iterates.record("pendulum", 0, overrides, tmp_path)
    history = json.loads((tmp_path / "history.json").read_text())["history"]
    both = reptile_attempts.from_iterates(tmp_path, steps=(1,))
    sel, last = both["selected"], both["last"]
    assert set(sel) == set(last) == set(systems.get("pendulum").params.ood)
    entry = next(iter(sel.values()))
    end = last[next(iter(sel))]
    assert end["selection"] is None and end["meta_trace"] == entry["meta_trace"]
    assert end["reptile"]["figures"][0] == entry["meta_trace"][3]  # the last iterate, k = 0
    assert entry["reptile"]["figures"][0] == entry["meta_trace"][entry["selection"]["unit"]]
    scores = entry["selection"]["scores"]
    assert "validation_score" not in history[0]  # the recorded run does not score: afterwards does
    assert entry["selection"]["unit"] == min(range(len(scores)), key=lambda i: (scores[i], i))
    settings = apply_overrides(for_system("pendulum", seed=0), overrides)
    ckpt = learn.meta_train(settings)
    assert scores[1:] == [r["validation_score"] for r in ckpt.meta["history"]]
    assert scores[0] == ckpt.meta["selection"]["start_score"]
    assert ckpt.meta["selection"]["unit"] == entry["selection"]["unit"]
    assert ckpt.meta["selection"]["score"] == entry["selection"]["score"]
    assert [row["iterate"] for row in entry["diagnosis"]] == list(range(4))
    assert set(entry["diagnosis"][1]["inner"]) == {"old", "own", "average", "kept"}
    assert entry["selection"]["truncated"] is False
    # a run still going (2 of 3 meta-iterations done) past the wait: selected among Theta_0..Theta_2, and said so
    run = json.loads((tmp_path / "history.json").read_text())
    (tmp_path / "history.json").write_text(json.dumps({**run, "done": 2}))
    part = next(iter(reptile_attempts.from_iterates(tmp_path, (1,), ("selected",), wait=0.01, until=0.0)["selected"].values()))
    assert part["selection"]["iterates"] == 2 and part["selection"]["truncated"] is True
    assert part["selection"]["unit"] == min(range(3), key=lambda i: (scores[i], i))


def test_the_benchmark_clis_refuse_a_bad_setting_in_one_line(tmp_path, capsys):
    from benchmarks import meta_iterates, reptile_attempts

    assert meta_iterates.main(["--seed", "0", "--set", "reptile.select_tasks=-1", "--dir", str(tmp_path / "it")]) == 2
    assert reptile_attempts.main(["car", "--seeds", "0", "--set", "reptile.nope=1", "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "select_tasks" in err[0] and "nope" in err[1] and not any("Traceback" in e for e in err)
    assert not (tmp_path / "x.json").exists()
