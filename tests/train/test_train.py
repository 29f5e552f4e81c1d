"""Learning: losses, the Reptile update, networks, a quick meta-training run, checkpoints, CLIs."""

import dataclasses
import os
import subprocess
import sys

import pytest
import torch

import systems
from train import learn, losses, lqr, metrics
from train.checkpoint import CheckpointError, load
from train.dlearning import Adam, Family, iteration, rollout_success, safeguard, sample_states, stack
from train.settings import SettingsError, TrainSettings, apply_overrides, for_system, from_dict, quick

t = torch.tensor


# ---- losses, by hand -------------------------------------------------------------------------
def test_loss_V_by_hand():
    V_x, V_next, V_0 = t([[1.0, -0.5]]), t([[0.99, -0.4]]), t([0.1])  # Vdot = [-1, 10]
    assert losses.loss_V(V_x, V_next, V_0, 0.01, "paper").item() == pytest.approx(0.5 * (0.0 + 10.5) + 0.01)
    # margin: 100 * 0.01 + 10 * mean(0, 0.5) + mean(relu(-0.5), relu(10.5))
    assert losses.loss_V(V_x, V_next, V_0, 0.01, "margin", 0.5, 100.0, 10.0).item() == pytest.approx(1.0 + 2.5 + 5.25)
    # rate: relu(Vdot + 2 V) = relu(-1 + 2), relu(10 - 1)
    assert losses.loss_V(V_x, V_next, V_0, 0.01, "rate", w0=0.0, wneg=0.0, rate=2.0).item() == pytest.approx(0.5 * (1.0 + 9.0))


def test_loss_D_by_hand_and_target_gets_no_gradient():
    D, target, D0 = t([[1.0, 2.0]]), t([[0.0, 1.0]], requires_grad=True), t([0.5])
    L = losses.loss_D(D, target, D0, z2=t([[0.0, 1.0]]), lam=1.0)
    assert L.item() == pytest.approx(0.5 * (1.0 + 0.25) + 0.25)
    assert not L.requires_grad  # the Vdot target is detached


def test_loss_pi_by_hand():
    D, z2 = t([[1.0, -2.0]]), t([[1.0, 0.0]])
    assert losses.loss_pi(D, z2, 1.0, "paper").item() == pytest.approx(0.5 * ((0.5 + 1.0) + (-2.0 + 0.0)))
    assert losses.loss_pi(D, z2, 1.0, "sharp").item() == pytest.approx(10.0 * 1.0 + 50.0 * -0.5 + 100.0 * 1.0)
    with pytest.raises(ValueError, match="unknown policy loss"):
        losses.loss_pi(D, z2, 1.0, "greedy")


# ---- Reptile update -------------------------------------------------------------------------
def test_reptile_update_equals_formula():
    theta = {"V": {"w": t([1.0, 2.0])}, "D": {"w": t([0.0])}, "pi": {"w": t([4.0])}}
    adapted = {"V": {"w": t([[2.0, 2.0], [4.0, 0.0]])}, "D": {"w": t([[1.0], [3.0]])}, "pi": {"w": t([[0.0], [2.0]])}}
    rates = dataclasses.replace(TrainSettings().reptile, eps_V=0.5, eps_D=1.0, eps_pi=0.25)
    new = learn.reptile_update(theta, adapted, rates)
    # Theta + eps * mean_j(Theta_j - Theta)
    torch.testing.assert_close(new["V"]["w"], t([1.0 + 0.5 * (3.0 - 1.0), 2.0 + 0.5 * (1.0 - 2.0)]))
    torch.testing.assert_close(new["D"]["w"], t([2.0]))
    torch.testing.assert_close(new["pi"]["w"], t([4.0 + 0.25 * (1.0 - 4.0)]))


def test_effort_term_by_hand():
    w, z2 = t([[[1.0, 2.0], [0.0, 3.0]]]), t([[1.0, 2.0]])
    assert losses.effort(w, z2, 1.0).item() == pytest.approx(0.5 * (5.0 / 2.0 + 9.0 / 3.0))


# ---- safeguarded policy improvement ---------------------------------------------------------
def _pendulum_case(n_tasks=2):
    s = systems.get("pendulum")
    settings = quick(TrainSettings(system="pendulum", seed=0))
    fam, state = learn.initial_state(settings)  # pi regressed onto the stabilising LQR controller
    xi = s.params.nominal.expand(n_tasks, -1).clone()
    T = stack(state.theta, n_tasks)
    buf = fam.buffers(s.u_eq(xi))
    dl = dataclasses.replace(settings.dlearning, pi_check_steps=200, pi_check_states=64)
    return fam, T, buf, xi.float()[:, None, :], dl


def test_rollout_success_of_stabilising_and_destabilising_policies():
    fam, T, buf, xi32, dl = _pendulum_case()
    x0 = sample_states(fam.system, 2, 64, torch.Generator().manual_seed(1), 0.5)
    good = rollout_success(fam, T["pi"], buf["pi"], x0, xi32, 200)
    flipped = {k: v.detach().clone() for k, v in T["pi"].items()}
    last = [k for k in flipped if k.endswith("weight")][-1]
    flipped[last] = -flipped[last]  # positive feedback: pushes the pendulum over
    bad = rollout_success(fam, flipped, buf["pi"], x0, xi32, 200)
    assert good.tolist() == [1.0, 1.0]
    assert bad.max() < 0.5


def test_safeguard_drops_a_destabilising_step_and_keeps_a_harmless_one():
    fam, T, buf, xi32, dl = _pendulum_case()
    before = {k: v.detach().clone() for k, v in T["pi"].items()}
    last = [k for k in before if k.endswith("weight")][-1]
    with torch.no_grad():  # task 0: a destabilising step; task 1: no change at all
        T["pi"][last][0].mul_(-1.0)
    alpha = safeguard(fam, T, before, buf["pi"], xi32, dl, torch.Generator().manual_seed(2))
    assert alpha.tolist()[1] == 1.0
    assert alpha.tolist()[0] < 1.0
    # what is left of task 0's step does not lose rollouts
    x0 = sample_states(fam.system, 2, 64, torch.Generator().manual_seed(3), 0.5)
    kept = rollout_success(fam, {k: v.detach() for k, v in T["pi"].items()}, buf["pi"], x0, xi32, 200)
    assert kept[0] >= 0.9
    # the kept parameters are phi_before + alpha (phi_after - phi_before), task by task
    for k in before:
        after0 = -before[k][0] if k == last else before[k][0]
        torch.testing.assert_close(T["pi"][k][0].detach(), before[k][0] + alpha[0] * (after0 - before[k][0]))
        torch.testing.assert_close(T["pi"][k][1].detach(), before[k][1])


def test_safeguard_off_leaves_the_iteration_as_the_paper_writes_it():
    s = systems.get("pendulum")
    settings = quick(TrainSettings(system="pendulum", seed=0))
    fam, state = learn.initial_state(settings)
    xi = s.params.nominal[None]
    out = []
    for steps in (0, 50):
        T = stack(state.theta, 1)
        dl = dataclasses.replace(settings.dlearning, pi_check_steps=steps)
        stats = iteration(fam, T, xi, s.u_eq(xi), dl, torch.Generator().manual_seed(5))
        out.append((stats, T))
    (off, T_off), (on, T_on) = out
    assert off.accepted is None and on.accepted.shape == (1,)
    # the check runs after the policy step on the same random numbers: V and D are the same, and
    # pi is the unguarded step scaled by the kept fraction
    for net in ("V", "D"):
        for k in T_off[net]:
            torch.testing.assert_close(T_on[net][k], T_off[net][k], rtol=0, atol=0)
    a = float(on.accepted[0])
    for k, before in state.theta["pi"].items():
        torch.testing.assert_close(T_on["pi"][k][0].detach(), before + a * (T_off["pi"][k][0].detach() - before))


# ---- networks -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["pendulum", "car", "uav"])
def test_policy_keeps_trim_and_bounds(name):
    s = systems.get(name)
    fam = Family(s, quick(TrainSettings()).nets, seed=3)
    xi = s.params.ood[next(iter(s.params.ood))]
    pi = fam.module("pi", fam.initial_theta()["pi"], s.u_eq(xi))
    torch.testing.assert_close(pi(torch.zeros(s.n_x)), s.u_eq(xi).float(), rtol=0, atol=1e-7)
    u = pi(100 * sample_states(s, 1, 256, torch.Generator().manual_seed(0))[0])
    assert bool(((u >= s.u_low.float()) & (u <= s.u_high.float())).all())


def test_pd_lyapunov_net_is_positive_definite_at_random_init():
    s = systems.get("car")
    V = Family(s, TrainSettings().nets, seed=1).modules["V"]
    x = sample_states(s, 1, 2000, torch.Generator().manual_seed(1))[0]
    assert V(torch.zeros(s.n_x)).item() == 0.0
    z2 = ((x / Family(s, TrainSettings().nets).x_scale) ** 2).sum(-1)
    assert bool((V(x) >= 1e-2 * z2 * (1 - 1e-5)).all())


def test_vmapped_call_equals_module_call():
    s = systems.get("pendulum")
    fam = Family(s, quick(TrainSettings()).nets, seed=0)
    theta = fam.initial_theta()
    T = stack(theta, 3)
    x = sample_states(s, 3, 10, torch.Generator().manual_seed(0))
    buf = fam.buffers(s.u_eq(s.params.nominal).expand(3, 1))
    V = fam.module("V", theta["V"])
    torch.testing.assert_close(fam.call("V", T["V"], buf["V"], x), V(x), rtol=1e-6, atol=1e-6)


# ---- quick training runs --------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_meta():
    settings = quick(TrainSettings(system="pendulum", seed=0))
    return settings, learn.meta_train(settings)


def test_quick_meta_training_lowers_the_mean_task_loss(quick_meta):
    """The mean over tasks of L_V at the end of the inner loops falls from the first
    meta-iteration to the last. (L_D is not comparable across iterations: its target Vdot
    scales with V, which grows from its small initialisation.)"""
    settings, meta = quick_meta
    history = meta.meta["history"]
    assert len(history) == settings.reptile.meta_iterations
    assert history[-1]["loss_V"] < 0.8 * history[0]["loss_V"], [h["loss_V"] for h in history]


def test_V_does_not_collapse(quick_meta):
    """After training with the defaults, V stays clearly positive away from the equilibrium and
    decreases along most transitions of the learned closed loop."""
    _, meta = quick_meta
    s = meta.system
    x = sample_states(s, 1, 2000, torch.Generator().manual_seed(7))[0]
    with torch.no_grad():
        V = meta.V(x)
        Vn = meta.V(s.step(x, meta.pi(x), s.params.nominal.float()))
    far = (x.abs() / (0.5 * (s.box[1] - s.box[0])).float()).amax(-1) > 0.3
    assert V[far].min().item() > 1e-3
    assert V.std().item() > 1e-2
    assert ((Vn - V) < 0).float().mean().item() > 0.8


def test_paper_loss_with_plain_V_is_reported_as_selectable():
    """The paper's literal form stays available (and selectable from settings)."""
    s = apply_overrides(TrainSettings(), ["nets.v_form=plain", "dlearning.v_loss=paper"])
    assert s.nets.v_form == "plain" and s.dlearning.v_loss == "paper"
    fam = Family(systems.get("pendulum"), s.nets)
    assert fam.modules["V"].form == "plain"


def test_checkpoint_round_trip_and_adaptation(tmp_path, quick_meta):
    settings, meta = quick_meta
    path = tmp_path / "meta.pt"
    meta.save(path)
    back = load(path)
    x = sample_states(meta.system, 1, 64, torch.Generator().manual_seed(0))[0]
    for net in ("V", "pi"):
        torch.testing.assert_close(getattr(back, net)(x), getattr(meta, net)(x), rtol=0, atol=0)
    torch.testing.assert_close(back.D(x, back.pi(x)), meta.D(x, meta.pi(x)), rtol=0, atol=0)
    assert back.system.name == "pendulum" and back.xi is None
    assert back.meta["method"] == "reptile" and back.meta["seed"] == 0 and back.meta["schema"] == 1
    assert from_dict(back.meta["settings"]) == settings
    xi = back.system.xi(m=3.0, L=1.0, b=1.0)
    adapted = learn.adapt(back, xi, 1)
    adapted.save(tmp_path / "ad.pt")
    ad = load(tmp_path / "ad.pt", system="pendulum")
    torch.testing.assert_close(ad.xi, xi)
    assert ad.meta["adapted_from"] == "reptile" and ad.meta["source_sha256"] == back.meta["sha256"]
    with pytest.raises(CheckpointError, match="not 'uav'"):
        load(tmp_path / "ad.pt", system="uav")


def test_checkpoint_refuses_bad_files(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="not found"):
        load(missing)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load(empty)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(os.urandom(2048))
    with pytest.raises(CheckpointError, match="cannot read"):
        load(junk)
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    evil = tmp_path / "evil.pt"
    torch.save({"kind": "adaptcert-checkpoint", "x": Payload()}, evil)
    assert not marker.exists()
    marker_made_by_save = marker.exists()
    with pytest.raises(CheckpointError):
        load(evil)
    assert not marker.exists() and not marker_made_by_save


def test_lqr_checkpoint_stabilises_pendulum(tmp_path):
    settings = TrainSettings(system="pendulum", method="lqr")
    ck = learn.lqr_checkpoint(settings)
    ev = metrics.evaluate(ck.system, ck.pi, ck.xi, ck.system.initial_states)
    assert all(s is not None for s in ev.steps[0.3])
    ck.save(tmp_path / "lqr.pt")
    assert load(tmp_path / "lqr.pt").D is None


def test_gain_scheduled_lqr_hovers_uav():
    s = systems.get("uav")
    xi = s.params.ood["x1.5"]
    pi = lqr.GainScheduledLQR(s, m=float(xi[0]))
    x0 = 0.3 * sample_states(s, 1, 16, torch.Generator().manual_seed(0))[0].double()
    ev = metrics.evaluate(s, pi, xi, x0)
    assert ev.success_rate == 1.0


def test_metrics_report_non_convergence_as_none():
    x = torch.tensor([[[3.0]], [[2.0]], [[0.5]], [[0.2]], [[0.4]]])  # (T+1=5, B=1, n=1)
    steps = metrics.convergence_steps(x)
    assert steps[2.0] == [1] and steps[1.0] == [2] and steps[0.3] == [3]
    assert metrics.settle_steps(x, 0.3) == [None]  # leaves the ball again at the last step
    assert metrics.settle_steps(x, 0.45) == [3]
    assert metrics.first_below(x.norm(dim=-1), 0.1) == [None]


# ---- settings and CLI -----------------------------------------------------------------------
def test_settings_overrides_and_errors(tmp_path):
    s = apply_overrides(TrainSettings(), ["dlearning.d_steps=7", "seed=4", "nets.v_hidden=8,8"])
    assert s.dlearning.d_steps == 7 and s.seed == 4 and s.nets.v_hidden == (8, 8)
    with pytest.raises(SettingsError, match="unknown setting"):
        apply_overrides(TrainSettings(), ["dlearning.nope=1"])
    with pytest.raises(SettingsError, match="cannot take the value"):
        apply_overrides(TrainSettings(), ["dlearning.d_steps=many"])


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.mark.slow
def test_cli_help_and_bad_input(tmp_path):
    for mod in ("train.run", "train.adapt"):
        r = _cli("-m", mod, "--help")
        assert r.returncode == 0 and "--out" in r.stdout
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[dlearning\nd_steps = 3")
    out = tmp_path / "x.pt"
    cases = [
        (["-m", "train.run", "--quick", "--xi", "mass=3", "--out", str(out)], "unknown parameter name"),
        (["-m", "train.run", "--quick", "--xi", "m=-3", "--out", str(out)], "must be positive"),
        (["-m", "train.run", "--config", str(bad_toml), "--out", str(out)], "malformed TOML"),
        (["-m", "train.run", "--quick", "--out", str(tmp_path / "missing" / "x.pt")], "output folder does not exist"),
        (["-m", "train.adapt", "--ckpt", str(tmp_path / "none.pt"), "--xi", "m=3", "--out", str(out)], "checkpoint not found"),
    ]
    for args, message in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr and "Traceback" not in r.stderr
        assert not out.exists()


@pytest.mark.slow
def test_cli_quick_run_adapt_and_resume(tmp_path):
    out = tmp_path / "meta.pt"
    r = _cli("-m", "train.run", "--quick", "--no-progress", "--out", str(out), "--set", "save_every=1")
    assert r.returncode == 0, r.stderr
    assert out.exists() and (tmp_path / "meta.pt.json").exists() and not (tmp_path / "meta.pt.resume").exists()
    ad = tmp_path / "ad.pt"
    r = _cli("-m", "train.adapt", "--ckpt", str(out), "--xi", "m=3,L=1,b=1", "--iterations", "1", "--no-progress", "--out", str(ad))
    assert r.returncode == 0, r.stderr
    assert load(ad).meta["method"] == "adapted"


@pytest.mark.slow
def test_resume_continues_exactly():
    """Saving the run state after one meta-iteration and continuing gives the same parameters
    as an uninterrupted run (fixed seed; Adam state is fresh each iteration by design)."""
    settings = quick(TrainSettings(system="pendulum", seed=3))
    settings.reptile = dataclasses.replace(settings.reptile, meta_iterations=2)
    full = learn.meta_train(settings)
    fam, state = learn.initial_state(settings)
    learn.run_units(state, 1, lambda st: learn.meta_step(fam, st, settings))
    import io

    buffer = io.BytesIO()
    torch.save(state.to_payload(), buffer)
    buffer.seek(0)
    saved = learn.RunState.from_payload(torch.load(buffer, weights_only=True))
    resumed = learn.meta_train(settings, state=saved)
    for net in ("V", "D", "pi"):
        for (name, a), b in zip(getattr(full, net).state_dict().items(), getattr(resumed, net).state_dict().values()):
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=f"{net}.{name}")


@pytest.mark.slow
def test_same_seed_same_checkpoint_different_seed_different():
    settings = quick(TrainSettings(system="pendulum", seed=11))
    settings.reptile = dataclasses.replace(settings.reptile, meta_iterations=1)
    a, b = learn.meta_train(settings), learn.meta_train(settings)
    c = learn.meta_train(dataclasses.replace(settings, seed=12))
    for net in ("V", "D", "pi"):
        for (name, x), y, z in zip(getattr(a, net).state_dict().items(), getattr(b, net).state_dict().values(), getattr(c, net).state_dict().values()):
            torch.testing.assert_close(x, y, rtol=0, atol=0, msg=f"{net}.{name}")
    assert any(not torch.equal(x, z) for x, z in zip(a.V.state_dict().values(), c.V.state_dict().values()))


@pytest.mark.slow
@pytest.mark.parametrize("name, N, changes", [
    ("pendulum", 1, {}),
    ("pendulum", 2, {}),
    ("pendulum", 1, {"nets.v_hidden": (64, 64), "nets.v_features": 16, "nets.d_hidden": (64, 64), "nets.pi_hidden": (32,)}),
    ("car", 1, {"nets.v_form": "plain", "nets.d_form": "affine", "dlearning.v_loss": "paper", "dlearning.pi_check_steps": 20}),
    ("uav", 1, {"dlearning.pi_effort": 0.1, "dlearning.pi_prox": 0.5, "dlearning.pi_loss": "sharp", "dlearning.v_loss": "rate"}),
])
def test_fast_iteration_equals_the_reference_path_bitwise(name, N, changes):
    """The default path (N = 1: module copies without vmap; foreach Adam) gives bit for bit the
    parameters and losses of the reference path (vmap, torch.optim.Adam), over two iterations."""
    settings = quick(for_system(name, seed=0))
    for key, value in changes.items():
        section, field = key.split(".")
        setattr(getattr(settings, section), field, value)
    settings.dlearning = dataclasses.replace(settings.dlearning, v_steps=12, d_steps=12, pi_steps=6)
    fam, state = learn.initial_state(settings)
    xi = fam.system.params.sample(N, torch.Generator().manual_seed(1))
    runs = []
    for reference in (True, False):
        T, gen = stack(state.theta, N), torch.Generator().manual_seed(5)
        stats = [iteration(fam, T, xi, fam.system.u_eq(xi), settings.dlearning, gen, reference=reference) for _ in range(2)]
        runs.append((T, stats))
    (T_ref, s_ref), (T_new, s_new) = runs
    for net in T_ref:
        for k in T_ref[net]:
            assert torch.equal(T_new[net][k], T_ref[net][k]), (net, k)
    assert [(s.loss_V, s.loss_D, s.loss_pi) for s in s_new] == [(s.loss_V, s.loss_D, s.loss_pi) for s in s_ref]
    assert T_new["V"][next(iter(T_new["V"]))].shape[0] == N


def test_foreach_adam_equals_torch_adam_bitwise():
    torch.manual_seed(0)
    w0 = [torch.randn(5, 3), torch.randn(3)]
    ours = [w.clone().requires_grad_(True) for w in w0]
    theirs = [w.clone().requires_grad_(True) for w in w0]
    opt, ref = Adam(ours, 3e-3), torch.optim.Adam(theirs, lr=3e-3)
    x = torch.randn(7, 5)
    for _ in range(25):
        opt.step(list(torch.autograd.grad(torch.tanh(x @ ours[0] + ours[1]).pow(2).sum(), ours)))
        ref.zero_grad()
        torch.tanh(x @ theirs[0] + theirs[1]).pow(2).sum().backward()
        ref.step()
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))
