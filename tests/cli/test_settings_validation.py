"""Settings and numeric options are validated: a bad value is one line naming the setting, exit
code 2, nothing written; from TOML files, --set overrides and from_dict alike."""

from __future__ import annotations

import importlib

import pytest

from train.settings import SettingsError, TrainSettings, apply_overrides, from_dict, quick

ENTRY = {name: importlib.import_module(name).main
         for name in ("train.run", "train.adapt", "train.experiments", "certify.run")}


pytestmark = pytest.mark.usefixtures("keep_threads")


def _refused(cli, argv, tmp_path, capsys, message):
    code = ENTRY[cli](argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err, err
    assert list(tmp_path.iterdir()) == [], "nothing written"
    return err


BAD_OVERRIDES = [
    ("reptile.meta_iterations=2.7", "setting reptile.meta_iterations must be an integer; got '2.7'"),
    ("reptile.tasks=0", "setting reptile.tasks must be > 0; got 0"),
    ("dlearning.samples=-5", "setting dlearning.samples must be > 0"),
    ("dlearning.v_steps=-1", "setting dlearning.v_steps must be >= 0; got -1"),
    ("dlearning.pi_lr=-1e-3", "setting dlearning.pi_lr must be > 0"),
    ("dlearning.v_lr=nan", "setting dlearning.v_lr must be finite; got nan"),
    ("dlearning.d_lr=inf", "setting dlearning.d_lr must be finite; got inf"),
    ("dlearning.d_steps=nan", "setting dlearning.d_steps must be finite"),
    ("dlearning.near_fraction=1.5", "setting dlearning.near_fraction must be in [0, 1]; got 1.5"),
    ("dlearning.pi_check_scale=0", "setting dlearning.pi_check_scale must be in (0, 1]; got 0.0"),
    ("dlearning.v_w0=-1", "setting dlearning.v_w0 must be >= 0"),
    ("nets.v_hidden=16,-4", "setting nets.v_hidden must be > 0; got -4"),
    ("nets.v_hidden=16,2.5", "setting nets.v_hidden must be an integer; got '2.5'"),
    ("seed=-3", "setting seed must be >= 0; got -3"),
    ("xi=m=nan", "setting xi must be finite"),
    ("dlearning.v_loss=typo", "setting dlearning.v_loss must be one of 'margin', 'paper', 'rate'; got 'typo'"),
    ("dlearning.pi_loss=typo", "setting dlearning.pi_loss must be one of 'paper', 'sharp'; got 'typo'"),
    ("nets.v_form=typo", "setting nets.v_form must be one of 'pd', 'plain'; got 'typo'"),
    ("nets.d_form=typo", "setting nets.d_form must be one of 'generic', 'affine'; got 'typo'"),
    ("method=typo", "setting method must be one of 'reptile', 'dlearning', 'lqr'; got 'typo'"),
    ("reptile.batched=maybe", "setting reptile.batched cannot take the value 'maybe'"),
]


@pytest.mark.parametrize("override, message", BAD_OVERRIDES)
def test_bad_override_is_refused(tmp_path, capsys, override, message):
    argv = ["--quick", "--no-progress", "--set", override, "--out", str(tmp_path / "m.pt")]
    _refused("train.run", argv, tmp_path, capsys, message)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """A D-learning checkpoint at quick sizes, with no iterations (cheap)."""
    from train import learn

    path = tmp_path_factory.mktemp("ckpt") / "dl.pt"
    learn.dlearning(quick(TrainSettings(method="dlearning", iterations=0, pretrain_steps=0))).save(path)
    return path


@pytest.mark.parametrize("override, message", BAD_OVERRIDES[:6] + BAD_OVERRIDES[15:16])
def test_bad_override_is_refused_by_adapt(learned, tmp_path, capsys, override, message):
    """train.adapt applies --set to the checkpoint's settings: the same checks."""
    argv = ["--ckpt", str(learned), "--xi", "m=3", "--set", override, "--no-progress", "--out", str(tmp_path / "a.pt")]
    _refused("train.adapt", argv, tmp_path, capsys, message)


@pytest.mark.parametrize("toml, message", [
    ("[reptile]\nmeta_iterations = 2.5\n", "setting reptile.meta_iterations must be an integer; got 2.5"),
    ("[dlearning]\nv_lr = nan\n", "setting dlearning.v_lr must be finite; got nan"),
    ("[dlearning]\nsamples = -3\n", "setting dlearning.samples must be > 0; got -3"),
    ("[dlearning]\nv_loss = \"typo\"\n", "setting dlearning.v_loss must be one of 'margin', 'paper', 'rate'; got 'typo'"),
    ("[dlearning]\nv_loss = 3\n", "setting dlearning.v_loss cannot take the value 3"),
    ("[reptile]\ntasks = true\n", "setting reptile.tasks cannot take the value True"),
    ("[nets]\nv_hidden = [16, 0]\n", "setting nets.v_hidden must be > 0; got 0"),
])
def test_bad_toml_is_refused(tmp_path, capsys, toml, message):
    cfg = tmp_path.parent / f"{tmp_path.name}.toml"
    cfg.write_text(toml)
    _refused("train.run", ["--quick", "--no-progress", "--config", str(cfg), "--out", str(tmp_path / "m.pt")], tmp_path, capsys,
             message)


def test_from_dict_validates():
    with pytest.raises(SettingsError, match="setting dlearning.v_loss must be one of"):
        from_dict({"dlearning": {"v_loss": "typo"}})
    with pytest.raises(SettingsError, match="setting reptile.eps_V must be >= 0"):
        from_dict({"reptile": {"eps_V": -0.1}})
    with pytest.raises(SettingsError, match="setting iterations must be finite"):
        from_dict({"iterations": float("inf")})


def test_valid_values_still_work():
    s = apply_overrides(TrainSettings(), ["dlearning.v_loss=rate", "dlearning.v_w0=0", "dlearning.pi_steps=0",
                                          "nets.v_hidden=8,8", "reptile.meta_iterations=7", "dlearning.v_lr=1e-4"])
    assert (s.dlearning.v_loss, s.dlearning.v_w0, s.dlearning.pi_steps) == ("rate", 0.0, 0)
    assert s.nets.v_hidden == (8, 8) and s.reptile.meta_iterations == 7 and s.dlearning.v_lr == 1e-4
    d = from_dict({"dlearning": {"near_fraction": 1, "v_steps": 10}, "xi": {"m": 2}})
    assert d.dlearning.near_fraction == 1.0 and isinstance(d.dlearning.near_fraction, float) and d.xi == {"m": 2.0}


def test_integer_valued_floats_are_accepted_as_integers():
    """Decision: 2.0 (or '2e3') for an integer setting is that integer; only a fractional part is refused."""
    s = apply_overrides(TrainSettings(), ["reptile.meta_iterations=2.0", "dlearning.d_steps=2e3"])
    assert s.reptile.meta_iterations == 2 and type(s.reptile.meta_iterations) is int
    assert s.dlearning.d_steps == 2000 and type(s.dlearning.d_steps) is int
    assert from_dict({"reptile": {"tasks": 3.0}}).reptile.tasks == 3


@pytest.mark.parametrize("argv, message", [
    (["--budget", "0"], "--budget must be > 0; got 0.0"),
    (["--budget", "-1"], "--budget must be > 0"),
    (["--budget", "inf"], "--budget must be finite; got inf"),
    (["--budget", "nan"], "--budget must be finite; got nan"),
    (["--seed", "-1"], "--seed must be >= 0; got -1"),
    (["--margins-scale", "1.5"], "--margins-scale must be in (0, 1]; got 1.5"),
    (["--dt", "0"], "--dt must be > 0"),
    (["--shell-stack", "1"], "--shell-stack must be > 1; got 1.0"),
    (["--shell-stack", "nan"], "--shell-stack must be finite; got nan"),
    (["--threads", "0"], "thread count must be a positive integer"),
])
def test_certify_numeric_options(tmp_path, capsys, argv, message):
    _refused("certify.run", ["--ckpt", str(tmp_path / "none.pt"), "--quick", "--no-progress", *argv,
                             "--out", str(tmp_path / "c.json")], tmp_path, capsys, message)


@pytest.mark.parametrize("cli, argv, message", [
    ("train.adapt", ["--ckpt", "none.pt", "--xi", "m=3", "--seed", "-1"], "--seed must be >= 0; got -1"),
    ("train.adapt", ["--ckpt", "none.pt", "--xi", "m=3", "--iterations", "-2"], "--iterations must be >= 0; got -2"),
    ("train.run", ["--quick", "--seed", "-1"], "setting seed must be >= 0; got -1"),
    ("train.experiments", ["table2", "--quick", "--seeds", "0", "-1"], "--seeds must be >= 0; got -1"),
    ("train.experiments", ["car", "--quick", "--steps", "0"], "--steps must be > 0; got 0"),
])
def test_other_numeric_options(tmp_path, capsys, cli, argv, message):
    name = "r.json" if cli == "train.experiments" else "m.pt"
    _refused(cli, [*argv, "--no-progress", "--out", str(tmp_path / name)], tmp_path, capsys, message)
