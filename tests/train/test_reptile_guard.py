"""The guarded Reptile meta-update (reptile.guard): the averaged policy is rolled out on the sampled
tasks and kept, halved or dropped; V and D take their plain Reptile step either way."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from train import learn
from train.dlearning import rollout_success, sample_states, stack
from train.settings import SettingsError, TrainSettings, quick


def _case(eps_pi=1.0, n_tasks=3):
    """The quick pendulum with pi regressed onto LQR (500 steps: stabilising), the guard on, N sampled tasks."""
    settings = quick(TrainSettings(system="pendulum", seed=0))
    settings.dlearning = dataclasses.replace(settings.dlearning, pi_check_steps=200, pi_check_states=32)
    settings.reptile = dataclasses.replace(settings.reptile, guard=True, eps_pi=eps_pi, tasks=n_tasks)
    settings.pretrain_steps = 500
    fam, state = learn.initial_state(settings)
    xis = fam.system.params.sample(n_tasks, torch.Generator().manual_seed(4))
    return settings, fam, state, xis


def _adapted(theta, n_tasks, pi_scale):
    """Stacked 'inner-loop results': V and D moved by +0.1, pi's output layer scaled by pi_scale."""
    T = {net: {k: v.detach().clone() for k, v in d.items()} for net, d in stack(theta, n_tasks).items()}
    for net in ("V", "D"):
        for k in T[net]:
            T[net][k] += 0.1
    last = [k for k in T["pi"] if k.endswith("weight")][-1]
    T["pi"][last] *= pi_scale
    return T


def _successes(fam, pi, xis, settings, seed=7):
    N = len(xis)
    x0 = sample_states(fam.system, N, 64, torch.Generator().manual_seed(seed), settings.dlearning.pi_check_scale)
    tasks = {k: v.unsqueeze(0).expand(N, *v.shape) for k, v in pi.items()}
    buf = fam.buffers(fam.system.u_eq(xis))["pi"]
    return float(rollout_success(fam, tasks, buf, x0, xis.float()[:, None, :], settings.dlearning.pi_check_steps).mean())


@pytest.mark.slow
def test_a_destabilising_meta_update_of_pi_is_dropped_and_V_D_still_move():
    settings, fam, state, xis = _case()
    # output layer times -7: every candidate phi + alpha (phi_a - phi), alpha = 1, 1/2, 1/4, has it
    # times 1 - 8 alpha = -7, -3, -1: positive feedback that pushes the pendulum over
    adapted = _adapted(state.theta, len(xis), -7.0)
    plain = learn.reptile_update(state.theta, adapted, settings.reptile)
    assert _successes(fam, state.theta["pi"], xis, settings) >= 0.9  # the old policy stabilises
    assert _successes(fam, plain["pi"], xis, settings) < 0.5  # the unguarded average does not
    new, alpha, (base, got) = learn.guarded_update(fam, state.theta, adapted, xis, settings, torch.Generator().manual_seed(1))
    assert alpha == 0.0 and got == base
    for k, v in state.theta["pi"].items():
        torch.testing.assert_close(new["pi"][k], v, rtol=0, atol=0)
    for net in ("V", "D"):
        for k in plain[net]:
            torch.testing.assert_close(new[net][k], plain[net][k], rtol=0, atol=0)
            assert not torch.equal(new[net][k], state.theta[net][k])


def test_a_harmless_meta_update_is_kept_whole():
    settings, fam, state, xis = _case(eps_pi=0.5)
    adapted = _adapted(state.theta, len(xis), 1.1)  # a slightly stronger feedback
    plain = learn.reptile_update(state.theta, adapted, settings.reptile)
    new, alpha, (base, got) = learn.guarded_update(fam, state.theta, adapted, xis, settings, torch.Generator().manual_seed(1))
    assert alpha == 1.0 and got >= base
    for net in plain:
        for k in plain[net]:
            torch.testing.assert_close(new[net][k], plain[net][k], rtol=0, atol=0)


def test_the_step_is_halved_until_no_fewer_rollouts_succeed(monkeypatch):
    """A rollout check that fails every candidate farther than 0.3 of the full step from the old pi:
    alpha = 1 and 1/2 are refused, alpha = 1/4 is kept, and the kept pi is phi + alpha (phi' - phi)."""
    settings, fam, state, xis = _case(eps_pi=1.0)
    adapted = _adapted(state.theta, len(xis), -1.0)
    plain = learn.reptile_update(state.theta, adapted, settings.reptile)
    old = state.theta["pi"]
    full = max(float((plain["pi"][k] - v).abs().max()) for k, v in old.items())
    calls = []

    def fake(fam_, pi, buf, x0, xi32, steps, vmapped=False):
        dist = max(float((pi[k][0] - v).abs().max()) for k, v in old.items())
        calls.append(dist / full)
        return torch.full((xi32.shape[0],), 1.0 if dist <= 0.3 * full else 0.0)

    monkeypatch.setattr(learn, "rollout_success", fake)
    new, alpha, _ = learn.guarded_update(fam, state.theta, adapted, xis, settings, torch.Generator().manual_seed(1))
    assert alpha == 0.25
    assert calls == pytest.approx([0.0, 1.0, 0.5, 0.25])  # the old pi first, then the halvings in turn
    for k, v in old.items():
        torch.testing.assert_close(new["pi"][k], v + 0.25 * (plain["pi"][k] - v))


@pytest.mark.slow
def test_meta_step_records_the_guard_and_refuses_it_without_a_rollout_horizon():
    settings, fam, state, _ = _case()
    rec = learn.meta_step(fam, state, settings)
    assert rec["pi_meta_step_kept"] in (0.0, 0.25, 0.5, 1.0)
    base, got = rec["guard_successes"]
    assert got >= base
    settings.dlearning = dataclasses.replace(settings.dlearning, pi_check_steps=0)
    with pytest.raises(SettingsError, match="pi_check_steps"):
        learn.meta_train(settings)


@pytest.mark.slow
def test_guard_off_is_the_plain_reptile_average():
    """Off (every plant's default but those that set it), a meta-step is the sampled tasks' inner
    loops and reptile_update, on the same random numbers as before the guard existed."""
    settings, fam, state, _ = _case()
    settings.reptile = dataclasses.replace(settings.reptile, guard=False)
    gen = torch.Generator()
    gen.set_state(state.generator.get_state())
    xis = fam.system.params.sample(settings.reptile.tasks, gen)
    adapted, _ = learn._inner_loops(fam, state.theta, xis, settings, gen)
    expected = learn.reptile_update(state.theta, adapted, settings.reptile)
    rec = learn.meta_step(fam, state, settings)
    assert "pi_meta_step_kept" not in rec
    for net in expected:
        for k in expected[net]:
            torch.testing.assert_close(state.theta[net][k], expected[net][k], rtol=0, atol=0)
    assert torch.equal(state.generator.get_state(), gen.get_state())


def test_train_run_refuses_the_guard_without_a_rollout_horizon_in_one_line(tmp_path, capsys):
    """On the pendulum (pi_check_steps = 0 by default) the guard cannot run: exit 2, one line, no file."""
    from train.run import main

    out = tmp_path / "meta.pt"
    assert main(["--quick", "--set", "reptile.guard=true", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pi_check_steps" in err and "Traceback" not in err
    assert not out.exists()
