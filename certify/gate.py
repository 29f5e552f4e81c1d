"""python -m certify.gate: fail when a candidate certificate is weaker than the baseline.

Example:
  python -m certify.gate --baseline configs/ci/baseline.json --candidate cert.json --tolerance 0.02 [--check]
Exit 0: no regression; 1: a regression, a refused comparison, or a candidate whose proof does not
check (the output says which, by how much, and which figure to look at); 2: bad input (a baseline of
another system or other input bounds included: no flag compares those).

Conditions (:func:`conditions`). Certificates are compared only when certified under the same
conditions: identity.xi, identity.box, the time setting (identity.time and dt) and identity.settings
(compared field by field, recursively). Each difference is refused (exit 1, every differing field
named) unless accepted: --accept-xi, --accept-box, --accept-time, --accept-settings (the accepted
differences are then named in the output). Not refused: seeds (``seed`` fields: another seed draws
other samples of the same tests, which the interval comparison below allows for; named in a note);
settings fields only one certificate records (another code version: named, not compared); time
limits at or above certify.search.progress.NO_LIMIT (and the reach step's 0) all count as "no limit".
Ignored, as no certified figure depends on them (:data:`IGNORED_SETTINGS`): settings.roa.record_max_dim
(how many proven boxes the report's margin map keeps).

Levels (:func:`same_v`). roa.rho, roa.rho0, roa.rho_upper and roa.rho_sampled are levels of V,
compared only between certificates of the same V: the same quadratic V = x^T P x (identity.lyapunov,
or a QuadraticV network, with equal P), or the same V network (the same checkpoint file by its
recorded sha256, the same recorded model sha256 of train.checkpoint.model_sha256, or the two
checkpoints' V with equal type, config and parameters). For different V's, or where the V's cannot
be told apart, levels have no common scale: they are not compared (shown "n/c", the output says
why) and the certified volume, roa.volume_fraction of the same box, is what is compared. Ellipsoid
levels (lmi.*, core.*) are shown as changes only where their P (details.lmi.P, details.core.P) are
equal.

Regressions (:func:`compare`). A baseline figure whose evidence level dropped in the candidate
(verified > sampled > undecided > falsified) or that the candidate lacks; a guarded figure
(roa.volume_fraction, and roa.rho for the same V) that shrank beyond the noise and the tolerance:
the candidate's upper bound below (1 - tolerance) x the baseline's lower bound, where a verified
figure's bounds are its value (the rule is then cand < (1 - tolerance) x base) and a sampled
fraction's are its Clopper-Pearson interval at its own confidence (from its value, n and beta). If
the true fractions have p_cand >= (1 - tolerance) p_base, that verdict needs one of the two
intervals to miss its true value: a false alarm has probability at most beta_base + beta_cand
(0.002 at the default 99.9%). A drop within the noise is not a regression; a note names it with both
intervals. With an accepted box difference roa.volume_fraction is compared as a volume (the fraction
times the box's volume). The other figures' values are shown, not compared.

With ``--check`` the gate first replays the candidate's stored proof with ``certify.check``
(optionally against ``--ckpt``) and fails unless it is ``valid``; it then relies only on what the check
re-derived (:func:`rely`), not on the candidate's word: a verified figure counts at the value the check
re-derived (``Report.rederived``); one it did not re-derive is not relied on (it fails the gate, named
"not re-derived by the check", whether or not it is guarded or the baseline holds it). The guarded
sampled figure ``roa.volume_fraction`` is re-sampled by the gate (:func:`resample`: the candidate's
checkpoint V, as certify.check rebuilds it, at the re-derived rho on ``identity.box``;
``--sample-seed``, at least ``MIN_SAMPLES`` states, Clopper-Pearson at the figure's confidence); a
stated value whose interval misses the re-sampled one is forged and fails, and the re-sampled value
and interval are what is compared with the baseline's (re-sampled at the same states from the
baseline's own checkpoint when that loads, else its stated value). Where the candidate's checkpoint
cannot be re-sampled the fraction is not guarded, and the gate says so. Without ``--check`` the
figures are compared as stated.

The candidate may be a checkpoint that carries its certificate (``train.adapt --certify``):
  python -m certify.gate --baseline configs/ci/baseline.json --candidate adapted.pt [--check] [--recertify]
The embedded certificate is used only if it was computed for the checkpoint's own V, pi, system
and xi (their sha256, ``train.checkpoint.model_sha256``); a stale one fails the gate. ``--check``
replays its embedded proof against the checkpoint's networks; ``--recertify`` certifies the
checkpoint afresh with the settings the certificate records, fails when the embedded figures claim
more than that gives, and compares the fresh certificate with the baseline.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import pathlib
import re
import sys
import tempfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adaptcert.structure import structure
from adaptcert.plumbing import UsageError, add_common_arguments, first_line, make_parser, run_main, sha256
from certify.certificate.document import Certificate, CertificateError, Evidence, Figure, Name, load_certificate

#: figures whose value must not shrink (larger is better); roa.rho only between certificates of the same V
GUARDED = Name.GUARDED
#: levels of V: compared only between certificates of the same V (:func:`same_v`)
V_LEVELS = (Name.RHO, Name.RHO0, Name.RHO_UPPER, Name.RHO_SAMPLED)
#: levels of an ellipsoid x^T P x <= c, with the details entry holding its P: compared only for equal P
ELLIPSOID_LEVELS = {Name.LMI_C: "lmi", Name.LMI_ULTIMATE: "lmi", Name.CORE_C: "core", Name.CORE_ULTIMATE: "core"}
#: settings no certified figure depends on: not compared (dotted path below identity.settings: why)
IGNORED_SETTINGS = {"roa.record_max_dim": "how many proven boxes the report's margin map keeps"}
#: the conditions the two certificates must share, with the option that accepts a difference
ACCEPT = {"xi": "--accept-xi", "box": "--accept-box", "time": "--accept-time", "settings": "--accept-settings"}
_DIFFER = {"xi": "xi differs", "box": "the box differs", "time": "the time setting differs", "settings": "the settings differ"}
#: the gate's own seed for re-sampling sampled figures (``--sample-seed``), and its least sample count
SAMPLE_SEED = 0
MIN_SAMPLES = 20000


@dataclass
class Row:
    name: str
    base_value: object
    cand_value: object
    base_evidence: Evidence | None
    cand_evidence: Evidence | None
    problem: str  # "" when fine
    #: what the problem means, by how much, and which figure to look at (printed below the table)
    detail: str = ""
    #: False where the values have no common scale (levels of different V's): shown "n/c"
    compared: bool = True
    #: a remark that is not a problem (a drop within the sampling noise)
    note: str = ""

    def cells(self) -> list[str]:
        ev = [e.value if e else "missing" for e in (self.base_evidence, self.cand_evidence)]
        change = _change(self.base_value, self.cand_value) if self.compared else "n/c"
        return [self.name, _fmt(self.base_value), _fmt(self.cand_value), change,
                f"{ev[0]} -> {ev[1]}", self.problem or "ok"]


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[...]"
    return str(v)


def _change(a: object, b: object) -> str:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and a != 0:
        return f"{(b - a) / abs(a) * 100:+.2f}%"
    return ""


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _stated_interval(f):
    """The Clopper-Pearson interval of a stated fraction (value, n, beta); None when it is not one."""
    from certify.search.roa import clopper_pearson

    n, beta = f.n, f.beta
    if not (isinstance(n, int) and not isinstance(n, bool) and n > 0 and _number(f.value) and 0.0 <= f.value <= 1.0
            and _number(beta) and 0.0 < beta < 1.0):
        return None
    return clopper_pearson(int(round(f.value * n)), n, float(beta))


def interval(f: Figure) -> tuple[float, float, float | None] | None:
    """(low, high, confidence) of a figure's value: a sampled fraction's Clopper-Pearson interval at
    its own confidence (recomputed from value, n and beta; else its stated ``ci`` where that holds the
    value); the value itself for any other finite number (confidence None); None without one."""
    if not _number(f.value) or not math.isfinite(f.value):
        return None
    if f.evidence is Evidence.SAMPLED:
        st = _stated_interval(f)
        if st is not None:
            return st.low, st.high, 1.0 - st.beta
        ci = f.extra.get("ci")
        if isinstance(ci, list) and len(ci) == 2 and all(_number(c) for c in ci) and ci[0] <= f.value <= ci[1]:
            conf = f.extra.get("confidence")
            return float(ci[0]), float(ci[1]), conf if _number(conf) else None
    return float(f.value), float(f.value), None


def _iv(lo: float, hi: float, conf: float | None) -> str:
    return f"[{lo:.4g}, {hi:.4g}]" + (f" at {conf * 100:.4g}%" if conf is not None else "")


def _hint(name: str, base: Certificate, cand: Certificate, not_compared: dict[str, str]) -> str:
    """Which figure to look at when ``name`` shrank."""
    def pair(n: str) -> str:
        return f"{_fmt(base.value(n))} -> {_fmt(cand.value(n))}"

    if name == Name.RHO:
        return (f"look at {Name.RHO_UPPER} ({pair(Name.RHO_UPPER)}): where it shrank as much, the closed loop itself "
                "certifies less; where it did not, the proof stopped short of it (the bisection in details.roa)")
    if name == Name.VOLUME:
        if Name.RHO in not_compared:
            return (f"look at the candidate's V and {Name.RHO} (its level, not comparable with the baseline's: "
                    f"{not_compared[Name.RHO]}) and {Name.RHO_UPPER}")
        return f"look at {Name.RHO} ({pair(Name.RHO)}), the level whose set it measures, and {Name.RHO_UPPER} ({pair(Name.RHO_UPPER)})"
    return f"look at the candidate's {name}"


def compare(base: Certificate, cand: Certificate, tolerance: float = 0.02, guarded: tuple = GUARDED,
            not_compared: dict[str, str] | None = None, scale: dict[str, tuple[float, float]] | None = None) -> list[Row]:
    """One row per baseline figure, with the regression it shows ("" if none): a dropped evidence
    level, a missing figure, or a ``guarded`` figure that shrank beyond the noise and the tolerance
    (module docstring: the candidate's upper bound below (1 - tolerance) x the baseline's lower bound,
    :func:`interval`). ``not_compared``: figures whose values have no common scale (name: why; their
    evidence is still compared); ``scale``: (baseline, candidate) factors of a figure's value (a
    fraction of another box compared as a volume)."""
    not_compared, scale = dict(not_compared or {}), dict(scale or {})
    rows = []
    for name, bf in base.figures.items():
        cf = cand.figures.get(name)
        if cf is None:
            rows.append(Row(name, bf.value, None, bf.evidence, None, "missing in candidate",
                            f"{name} ({bf.evidence.value} in the baseline) is missing in the candidate: look at the step "
                            "that makes it (was it switched off, or did it stop before it?)"))
            continue
        sb, sc = scale.get(name, (1.0, 1.0))
        bv = bf.value * sb if _number(bf.value) else bf.value
        cv = cf.value * sc if _number(cf.value) else cf.value
        row = Row(name, bv, cv, bf.evidence, cf.evidence, "", compared=name not in not_compared)
        problems, details = [], []
        if cf.evidence.rank < bf.evidence.rank:
            problems.append(f"evidence dropped ({bf.evidence.value} -> {cf.evidence.value})")
            method = cf.method if len(cf.method or "") <= 120 else cf.method[:117] + "..."
            details.append(f"{name}'s evidence dropped from {bf.evidence.value} to {cf.evidence.value}: look at the "
                           f"candidate's {name} ({method or 'no method stated'})")
        if name in guarded and name not in not_compared and _number(bv) and bv > 0:
            bi, ci = interval(bf), interval(cf)
            if ci is None:
                if not problems:
                    problems.append("no value in candidate")
                    details.append(f"{name} has no value in the candidate ({cf.evidence.value}); {_hint(name, base, cand, not_compared)}")
            elif bi is not None:
                bl, bh, bconf = bi[0] * sb, bi[1] * sb, bi[2]
                cl, ch, cconf = ci[0] * sc, ci[1] * sc, ci[2]
                sampled = bconf is not None or cconf is not None
                drop = f"{_fmt(bv)} -> {_fmt(cv)} ({_change(bv, cv)})"
                if ch < (1.0 - tolerance) * bl:
                    problems.append(f"shrank beyond tolerance {tolerance:g}")
                    if sampled:
                        why = (f"beyond the sampling noise and the tolerance: the candidate's interval {_iv(cl, ch, cconf)} "
                               f"lies below (1 - {tolerance:g}) x the baseline's lower bound {bl:.4g} (baseline "
                               f"{_iv(bl, bh, bconf)})")
                    else:
                        why = f"more than the tolerance {tolerance:g} (relative)"
                    details.append(f"{name} shrank {drop}, {why}; {_hint(name, base, cand, not_compared)}")
                elif _number(cv) and cv < (1.0 - tolerance) * bv:
                    row.note = (f"{name} {drop} is within the sampling noise: the candidate's interval {_iv(cl, ch, cconf)} "
                                f"reaches (1 - {tolerance:g}) x the baseline's lower bound {bl:.4g} (baseline "
                                f"{_iv(bl, bh, bconf)}); not a regression")
        row.problem, row.detail = "; ".join(problems), "; ".join(details)
        rows.append(row)
    return rows


# ---- the conditions of the two certificates -----------------------------------------------------
def _show(v: Any) -> str:
    if isinstance(v, dict):
        return "{...}"
    if v is None:
        return "null"
    if isinstance(v, float):
        return f"{v:.10g}"
    if isinstance(v, (list, tuple)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def _no_limit(path: str, v: Any) -> Any:
    """A time limit that limits nothing (at or above NO_LIMIT; the reach step's 0) as "none"."""
    from certify.search.progress import NO_LIMIT

    key = path.rsplit(".", 1)[-1]
    if key in ("time_limit", "time_budget") and _number(v) and (v >= NO_LIMIT or (v == 0 and path.startswith("reach."))):
        return "no limit"
    return v


@dataclass
class Conditions:
    """How the two certificates' conditions differ (:func:`conditions`)."""

    #: part (a key of :data:`ACCEPT`): one line per difference
    differ: dict[str, list[str]] = field(default_factory=dict)
    #: seed fields that differ (not refused)
    seeds: list[str] = field(default_factory=list)
    #: settings fields only one certificate records (not compared)
    one_only: list[str] = field(default_factory=list)
    #: ignored settings fields that differ
    ignored: list[str] = field(default_factory=list)


def _default_setting(path: str) -> tuple[bool, Any]:
    """(whether this code's CertifySettings has the field ``path`` (dotted), its default value)."""
    from certify.api import CertifySettings

    node: Any = dataclasses.asdict(CertifySettings())
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _settings_diff(b: Any, c: Any, path: str, out: Conditions) -> None:
    if isinstance(b, dict) and isinstance(c, dict):
        for k in list(b) + [k for k in c if k not in b]:
            p = f"{path}.{k}" if path else str(k)
            if k not in c or k not in b:
                # a field one certificate does not record reads as this code's default (as certify.check reads
                # a missing kappa as 0): compared with that; only a field this code does not know is a note
                known, default = _default_setting(p)
                if not known:
                    out.one_only.append(f"settings.{p} ({'baseline' if k in b else 'candidate'} only)")
                else:
                    _settings_diff(b[k] if k in b else default, c[k] if k in c else default, p, out)
            else:
                _settings_diff(b[k], c[k], p, out)
        return
    bn, cn = _no_limit(path, b), _no_limit(path, c)
    if bn == cn and type(bn) is type(cn) or (_number(bn) and _number(cn) and bn == cn):
        return
    line = f"settings.{path}: {_show(bn)} (baseline) vs {_show(cn)} (candidate)"
    if path in IGNORED_SETTINGS:
        out.ignored.append(f"{line}: {IGNORED_SETTINGS[path]}")
    elif path.rsplit(".", 1)[-1] == "seed":
        out.seeds.append(line)
    else:
        out.differ.setdefault("settings", []).append(line)


def conditions(base: Certificate, cand: Certificate) -> Conditions:
    """Where the candidate was certified under other conditions than the baseline (module docstring):
    xi, box, time (time, dt) and settings (recursively: seeds, fields only one records and
    :data:`IGNORED_SETTINGS` apart). CertificateError (bad input) for another system or other input bounds."""
    bi, ci = base.identity, cand.identity
    for key, what in (("system", "systems"), ("u_bounds", "input bounds")):
        if bi.get(key) != ci.get(key):
            raise CertificateError(f"the certificates are for different {what} ({_show(bi.get(key))} vs {_show(ci.get(key))}): "
                                   "a baseline must be of the candidate's plant")
    out = Conditions()
    bx, cx = bi.get("xi"), ci.get("xi")
    if isinstance(bx, dict) and isinstance(cx, dict):
        for k in list(bx) + [k for k in cx if k not in bx]:
            if bx.get(k) != cx.get(k):
                out.differ.setdefault("xi", []).append(f"xi.{k}: {_show(bx.get(k))} (baseline) vs {_show(cx.get(k))} (candidate)")
    elif bx != cx:
        out.differ.setdefault("xi", []).append(f"xi: {_show(bx)} (baseline) vs {_show(cx)} (candidate)")
    if bi.get("box") != ci.get("box"):
        out.differ.setdefault("box", []).append(f"box: {_show(bi.get('box'))} (baseline) vs {_show(ci.get('box'))} (candidate)")
    for key in ("time", "dt"):
        if bi.get(key) != ci.get(key):
            out.differ.setdefault("time", []).append(f"{key}: {_show(bi.get(key))} (baseline) vs {_show(ci.get(key))} (candidate)")
    bs, cs = bi.get("settings"), ci.get("settings")
    if bs is None or cs is None:
        if bs is not None or cs is not None:
            out.one_only.append(f"settings ({'baseline' if bs is not None else 'candidate'} only)")
    else:
        _settings_diff(bs, cs, "", out)
    return out


def _conditions_notes(cond: Conditions, base: Certificate, cand: Certificate, accepted: set[str]) -> list[str]:
    notes = []
    for part, lines in cond.differ.items():
        if part in accepted:
            notes.append(f"note: compared although {_DIFFER[part]} (accepted by {ACCEPT[part]}):"
                         + "".join(f"\n  {ln}" for ln in lines))
    if cond.seeds:
        notes.append("note: the seeds differ (not refused: another seed draws other samples of the same tests; sampled "
                     "figures are compared by their intervals, levels with the tolerance):"
                     + "".join(f"\n  {ln}" for ln in cond.seeds))
    if cond.one_only:
        notes.append(f"note: settings only one certificate records (code versions {base.identity.get('code_version')} and "
                     f"{cand.identity.get('code_version')}), not compared: {', '.join(cond.one_only)}")
    if cond.ignored:
        notes.append("note: not compared (no certified figure depends on it):" + "".join(f"\n  {ln}" for ln in cond.ignored))
    return notes


def refusal(cond: Conditions, accepted: set[str]) -> list[str]:
    """The lines refusing a comparison under other conditions ([] when every difference is accepted)."""
    refused = [p for p in cond.differ if p not in accepted]
    if not refused:
        return []
    lines = ["refused: the candidate was certified under other conditions than the baseline, so a comparison would not "
             "tell whether it is worse:"]
    for part in refused:
        lines.append(f"  {_DIFFER[part]} ({ACCEPT[part]} compares anyway):")
        lines += [f"    {ln}" for ln in cond.differ[part]]
    lines.append(f"gate: FAIL (refused: {', '.join(_DIFFER[p] for p in refused)}; pass "
                 f"{' '.join(ACCEPT[p] for p in refused)} to compare anyway)")
    return lines


# ---- which V the levels are of ----------------------------------------------------------------
def _quadratic_key(P: Any) -> str:
    P = np.ascontiguousarray(np.asarray(P, dtype=np.float64))
    return f"x^T P x (P sha256 {hashlib.sha256(repr(P.shape).encode() + P.tobytes()).hexdigest()[:12]}...)"


def v_sha256(module) -> str:
    """sha256 of a V network's type, config and parameters (names, dtypes, shapes, bytes; sorted)."""
    from train.checkpoint import net_sha256

    return net_sha256(module, "V")


def v_key(cert: Certificate, cert_path: str | pathlib.Path, ckpt: str | None = None, loaded=None) -> tuple[str | None, str]:
    """What function the certificate's levels are of: (key, "") or (None, why it cannot be told).
    identity.lyapunov: V = x^T P x, keyed by P; otherwise the checkpoint's V: ``loaded`` (a checkpoint
    candidate: its embedded certificate is bound to it), else the checkpoint ``ckpt`` or the identity
    names (resolved as certify.check does), used only when its sha256 (or model sha256) is the recorded
    one; a QuadraticV network is keyed by its P, any other by :func:`v_sha256`."""
    ident = cert.identity
    if ident.get("lyapunov") is not None:
        P = (ident["lyapunov"] or {}).get("P") if isinstance(ident["lyapunov"], dict) else None
        try:
            return _quadratic_key(P), ""
        except (TypeError, ValueError):
            return None, "its identity.lyapunov holds no matrix P"
    if loaded is None:
        from train.checkpoint import load, model_sha256

        rec = ident.get("checkpoint") or {}
        path = ckpt or rec.get("path")
        if not path:
            return None, "it names no checkpoint file"
        p = pathlib.Path(path)
        if not p.is_file() and not p.is_absolute() and (pathlib.Path(cert_path).parent / p).is_file():
            p = pathlib.Path(cert_path).parent / p
        if not p.is_file():
            return None, f"its checkpoint {p} is not found"
        try:
            if rec.get("sha256"):
                if sha256(p) != rec["sha256"]:
                    return None, f"its checkpoint {p} is not the certified one (sha256 differs)"
                loaded = load(p)
            elif rec.get("model_sha256"):
                loaded = load(p)
                if model_sha256(loaded) != rec["model_sha256"]:
                    return None, f"its checkpoint {p} is not the certified one (model sha256 differs)"
            else:
                return None, "it records no sha256 of its checkpoint"
        except (UsageError, OSError, ValueError) as err:
            return None, f"its checkpoint cannot be read ({first_line(err)})"
    if type(loaded.V).__name__ == "QuadraticV":
        return _quadratic_key(loaded.V.P.detach().cpu().double().numpy()), ""
    return f"the V network (V sha256 {v_sha256(loaded.V)[:12]}...)", ""


def same_v(base: Certificate, base_path, cand: Certificate, cand_path, ckpt: str | None = None, loaded=None) -> tuple[bool, str]:
    """Whether the two certificates' levels are of the same V, and how that was told (or why not)."""
    bl, cl = base.identity.get("lyapunov"), cand.identity.get("lyapunov")
    if bl is None and cl is None:  # the recorded hashes first (the candidate's: of its loaded checkpoint, if one)
        br, cr = base.identity.get("checkpoint") or {}, cand.identity.get("checkpoint") or {}
        if loaded is not None:
            from train.checkpoint import model_sha256

            cr = {"model_sha256": model_sha256(loaded)}
        if br.get("sha256") and br.get("sha256") == cr.get("sha256"):
            return True, f"the same V: the same checkpoint file (sha256 {br['sha256'][:12]}...)"
        if br.get("model_sha256") and br.get("model_sha256") == cr.get("model_sha256"):
            return True, f"the same V: the same V and pi (model sha256 {br['model_sha256'][:12]}...)"
    bk, bwhy = v_key(base, base_path)
    ck, cwhy = v_key(cand, cand_path, ckpt, loaded)
    if bk is None or ck is None:
        whys = [f"the baseline's: {bwhy}"] * (bk is None) + [f"the candidate's: {cwhy}"] * (ck is None)
        return False, f"cannot tell whether the V's are the same ({'; '.join(whys)})"
    if bk == ck:
        return True, f"the same V: {bk}"
    return False, f"different V's (baseline: {bk}; candidate: {ck})"


def not_comparable(base: Certificate, cand: Certificate, v_same: bool, v_how: str) -> tuple[dict[str, str], list[str]]:
    """The levels whose values are not compared (name: why) and the notes saying so."""
    out, notes = {}, []
    present = [n for n in V_LEVELS if n in base.figures]
    if not v_same and present:
        for n in present:
            out[n] = v_how
        notes.append(f"note: levels not compared ({', '.join(present)}): {v_how}, so their levels have no common scale; "
                     f"the certified volume {Name.VOLUME} (the same box) is compared instead")
    for part in ("lmi", "core"):
        names = [n for n, p in ELLIPSOID_LEVELS.items() if p == part and n in base.figures]
        bP = ((base.details or {}).get(part) or {}).get("P")
        cP = ((cand.details or {}).get(part) or {}).get("P")
        if names and (bP is None or bP != cP):
            for n in names:
                out[n] = f"other P (details.{part}.P)"
            notes.append(f"note: ellipsoid levels not compared ({', '.join(names)}): their matrices details.{part}.P "
                         f"{'differ' if bP is not None and cP is not None else 'are not both recorded'}")
    return out, notes


def _box_volume(box: Any) -> float | None:
    try:
        lo, hi = (np.asarray(b, dtype=np.float64).reshape(-1) for b in box)
        v = float(np.prod(hi - lo))
    except (TypeError, ValueError):
        return None
    return v if lo.shape == hi.shape and math.isfinite(v) and v > 0 else None




# ---- what the gate relies on in a checked candidate ---------------------------------------------
@dataclass
class Reliance:
    """The candidate as the gate relies on it after certify.check replayed it (:func:`rely`)."""

    #: the candidate with re-derived values, the re-sampled fraction, figures not re-derived as undecided
    cand: Certificate
    #: the baseline, its sampled guarded figure re-sampled at the same states where its checkpoint loads
    base: Certificate
    #: the guarded figures whose values are compared (a fraction that cannot be re-sampled is not)
    guarded: tuple
    problems: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


#: certify.check's report lines, read where its Report has no ``rederived`` (:func:`rederived_of`)
_CHECKED = re.compile(r"checked  ([\w.]+)")
_NAME = re.compile(r"([\w.]+)")
_WEAKER = re.compile(r"([\w.]+) = \S+ \(the checker's own, (?:slightly )?wider bounds prove ([-+0-9.eE]+|inf)\b")

def rederived_of(rep, cand: Certificate) -> tuple[dict[str, float], bool]:
    """The verified figures the check re-derived in this run, with their values, and whether they
    were read from the report's lines: ``rep.rederived`` where the checker reports it; otherwise
    (a checker without it) a figure of a ``checked`` line that no ``not re-checked`` entry names, at
    its stated value; one the checker re-proves only more weakly, at the checker's value; and, the
    report being ``valid``, roa.rho and roa.rho0 (a valid report rests on no unchecked claim of rho)."""
    got = getattr(rep, "rederived", None)
    if got is not None:
        return {str(k): v for k, v in dict(got).items()}, False
    if rep.status != "valid":
        return {}, True
    verified = {k for k, f in cand.figures.items() if f.evidence is Evidence.VERIFIED}
    unchecked = {m.group(1) for u in rep.unchecked if (m := _NAME.match(u))}
    out: dict[str, float] = {}
    for line in rep.lines:
        m = _CHECKED.match(line)
        if m and m.group(1) in verified and m.group(1) not in unchecked:
            out[m.group(1)] = cand.value(m.group(1))
    for u in rep.unchecked:
        m = _WEAKER.match(u)
        if m and m.group(1) in verified:
            out[m.group(1)] = float(m.group(2))
    for name in (Name.RHO, Name.RHO0):
        if name in verified and name not in unchecked:
            out[name] = cand.value(name)
    return out, True


def level_sampler(cert: Certificate, cert_path: str | pathlib.Path, ckpt: str | None):
    """V of the certificate as certify.check rebuilds it (:func:`certify.check.load_loop`: its
    checkpoint, refused when the sha256 is not the certificate's; the quadratic V of
    ``identity.lyapunov`` where it holds one), as a function of states (N, n) to upper bounds of V
    (the checker's outward-rounded arithmetic); UsageError when it cannot be rebuilt."""
    from certify.check import load_loop
    from certify.kernels.arith import Iv, Jet

    loop = load_loop(cert, pathlib.Path(cert_path), ckpt)

    def V(x: np.ndarray) -> np.ndarray:
        out = np.empty(x.shape[0])
        for i in range(0, x.shape[0], 4096):
            part = x[i:i + 4096]
            out[i:i + part.shape[0]] = np.broadcast_to(loop.V(Jet(Iv(part))).v.hi, (part.shape[0],))
        return out

    return V


def resample(V, box, rho: float, n: int, beta: float, seed: int):
    """The fraction of n uniform states of ``box`` (the gate's generator at ``seed``) with V <= rho,
    with its Clopper-Pearson interval at confidence 1 - beta (:class:`certify.search.roa.Fraction`). The
    same seed, n and dimension give the same states (scaled to each box)."""
    from certify.search.roa import clopper_pearson

    lo, hi = (np.asarray(b, dtype=np.float64).reshape(-1) for b in box)
    u = np.random.default_rng(seed).random((n, lo.size))
    v = V(lo + (hi - lo) * u)
    return clopper_pearson(int(np.count_nonzero(v <= rho)), n, beta)


def rely(base: Certificate, cand: Certificate, rep, cand_V, base_V, seed: int = SAMPLE_SEED) -> Reliance:
    """What the gate may rely on in ``cand``, replayed by certify.check into ``rep`` (``valid``).

    Every verified figure counts at the value the check re-derived (:func:`rederived_of`); one it did
    not re-derive is not relied on: it counts as undecided and is a problem, named (whether or not it
    is guarded or the baseline holds it: a verified claim nothing re-derived, such as figures pasted
    from another certificate, does not pass); a guarded one stated above its re-derived value is a
    problem. ``roa.volume_fraction`` is re-sampled with ``cand_V`` (:func:`level_sampler`, or the
    reason it could not be built: then it is not guarded) at the re-derived rho; the stated value is
    forged (a problem) when its own interval misses the re-sampled one, and the re-sampled value is
    compared with the baseline's, re-sampled at the same states with ``base_V`` and the baseline's rho
    where that loads (else the baseline's stated value)."""
    rederived, inferred = rederived_of(rep, cand)
    figs, problems, notes = dict(cand.figures), {}, []
    base_figs, guarded = dict(base.figures), tuple(GUARDED)
    if inferred:
        notes.append("note: this certify.check reports no re-derived figures (Report.rederived); the gate reads them "
                     "from its 'checked' lines")
    ignored = []
    for name, f in cand.figures.items():
        if f.evidence is not Evidence.VERIFIED:
            continue
        if name not in rederived:
            ignored.append(name)
            figs[name] = Figure(f.value, Evidence.UNDECIDED, f"{f.method} [verified, not re-derived by the check]",
                                extra=dict(f.extra))
            problems[name] = "verified in the candidate, not re-derived by the check (not relied on)"
            continue
        r = rederived[name]
        if _number(f.value) and _number(r) and r != f.value:
            if name in GUARDED and not r >= f.value:
                problems[name] = f"stated {f.value:.9g}, the check re-derived {r:.9g}"
            figs[name] = dataclasses.replace(f, value=float(r))
    if ignored:
        notes.append(f"note: not relied on (verified in the candidate, not re-derived by the check): {', '.join(ignored)}")
    vf = cand.figure(Name.VOLUME)
    if vf is not None and vf.evidence is Evidence.SAMPLED:
        rho = rederived.get(Name.RHO)
        stated = _stated_interval(vf)
        if not _number(rho):
            problems.setdefault(Name.VOLUME, "not re-sampled: the check re-derived no rho")
        elif stated is None:
            problems[Name.VOLUME] = "the stated figure is not a sampled fraction (value in [0, 1], n, beta)"
        elif isinstance(cand_V, str):
            guarded = tuple(g for g in guarded if g != Name.VOLUME)
            notes.append(f"note: {Name.VOLUME} is not guarded: the candidate's V cannot be re-sampled ({cand_V})")
        else:
            bf = base.figure(Name.VOLUME)
            n = max(MIN_SAMPLES, vf.n, bf.n if bf is not None and isinstance(bf.n, int) else 0)
            fr = resample(cand_V, cand.identity["box"], float(rho), n, stated.beta, seed)
            how = (f"re-sampled by the gate: {round(fr.value * n)}/{n} states (seed {seed}) with V <= rho = {float(rho):.6g}, "
                   f"Clopper-Pearson [{fr.low:.4g}, {fr.high:.4g}] at confidence {1 - fr.beta:g}")
            notes.append(f"note: {Name.VOLUME}: {how}; stated {vf.value:.6g} (n = {vf.n}, [{stated.low:.4g}, {stated.high:.4g}])")
            if stated.high < fr.low or stated.low > fr.high:
                problems[Name.VOLUME] = (f"stated {vf.value:.6g} (n = {vf.n}) is outside the re-sampled interval "
                                         f"[{fr.low:.4g}, {fr.high:.4g}] (a forged figure)")
            figs[Name.VOLUME] = Figure.sampled(fr.value, how, n, fr.beta, ci=[fr.low, fr.high], confidence=1 - fr.beta)
            brho = base.value(Name.RHO) if base.evidence(Name.RHO) is Evidence.VERIFIED else None
            if bf is not None and bf.evidence is Evidence.SAMPLED and _number(brho) and not isinstance(base_V, str):
                bfr = resample(base_V, base.identity.get("box") or cand.identity["box"], float(brho), n, fr.beta, seed)
                bhow = (f"the baseline re-sampled at the same states (its V, rho = {float(brho):.6g}), "
                        f"Clopper-Pearson [{bfr.low:.4g}, {bfr.high:.4g}] at confidence {1 - bfr.beta:g}")
                base_figs[Name.VOLUME] = Figure.sampled(bfr.value, bhow, n, bfr.beta, ci=[bfr.low, bfr.high],
                                                        confidence=1 - bfr.beta)
                notes.append(f"note: {Name.VOLUME}: {bhow}: {bfr.value:.6g} (stated {bf.value:.6g})")
            elif bf is not None:
                why = base_V if isinstance(base_V, str) else "no verified rho or sampled fraction"
                notes.append(f"note: {Name.VOLUME}: compared with the baseline's stated value (not re-sampled: {why})")
    return Reliance(dataclasses.replace(cand, figures=figs), dataclasses.replace(base, figures=base_figs), guarded,
                    problems, notes)


def _merge(rows: list[Row], rel: Reliance) -> list[Row]:
    """The comparison's rows with the problems of :func:`rely` (a row of its own where the baseline lacks the figure)."""
    by = {r.name: r for r in rows}
    for name, why in rel.problems.items():
        if name in by:
            by[name].problem = why + (f"; {by[name].problem}" if by[name].problem else "")
            by[name].detail = f"{name}: {why}" + (f"; {by[name].detail}" if by[name].detail else "")
        else:
            cf = rel.cand.figure(name)
            rows.append(Row(name, None, cf.value if cf else None, None, cf.evidence if cf else None, why, f"{name}: {why}"))
    return rows


def table(rows: list[Row]) -> str:
    head = ["figure", "baseline", "candidate", "change", "evidence", "status"]
    data = [head] + [r.cells() for r in rows]
    widths = [max(len(r[i]) for r in data) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in data)




def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m certify.gate", __doc__)
    p.add_argument("--baseline", required=True, help="the baseline certificate (JSON)")
    p.add_argument("--candidate", required=True, help="the certificate to check against it (JSON), or a checkpoint "
                   "that carries its certificate (train.adapt --certify)")
    p.add_argument("--tolerance", type=float, default=0.02, help="relative shrink allowed beyond the sampling noise, in "
                   "[0, 1) (default 0.02): a regression is the candidate's upper bound below (1 - tolerance) x the "
                   "baseline's lower bound (a sampled fraction's Clopper-Pearson interval, a verified figure's value)")
    p.add_argument("--check", action="store_true", help="replay the candidate's stored proof (certify.check) before comparing")
    p.add_argument("--ckpt", help="with --check: the candidate's checkpoint (default: the path it records)")
    p.add_argument("--recertify", action="store_true", help="candidate checkpoint: certify it afresh and compare that")
    p.add_argument("--sample-seed", type=int, default=SAMPLE_SEED, metavar="N",
                   help=f"with --check: the seed of the gate's re-sampling of {Name.VOLUME} (default {SAMPLE_SEED})")
    a = p.add_argument_group("other conditions (refused unless accepted; every difference is named either way)")
    a.add_argument("--accept-settings", action="store_true", help="compare although identity.settings differ (e.g. a "
                   "--quick candidate against a baseline of the default sizes)")
    a.add_argument("--accept-xi", action="store_true", help="compare although identity.xi differs (another task)")
    a.add_argument("--accept-box", action="store_true", help=f"compare although identity.box differs ({Name.VOLUME} is "
                   "then compared as a volume: the fraction times the box's volume)")
    a.add_argument("--accept-time", action="store_true", help="compare although identity.time or identity.dt differs")
    add_common_arguments(p, progress=False)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_main(lambda: _gate(args), threads=args.threads)


def _gate(args: argparse.Namespace) -> int:
    """Compare the two certificates, print the table; 0 pass, 1 regression or refusal."""
    if not 0.0 <= args.tolerance < 1.0:  # (NaN fails too)
        raise CertificateError(f"--tolerance must be in [0, 1); got {args.tolerance}")
    base = load_certificate(args.baseline)
    accepted = {part for part in ACCEPT if getattr(args, f"accept_{part}")}
    rep = cand_V = loaded = None
    if is_checkpoint(args.candidate):
        if args.ckpt:
            raise CertificateError("--ckpt is for a JSON candidate; a checkpoint candidate is its own checkpoint")
        loaded, cand, proof, problem = embedded_of(args.candidate)
        if problem:
            print(f"gate: FAIL ({problem})")
            return 1
    else:
        if args.recertify:
            raise CertificateError("--recertify needs a checkpoint as --candidate")
        cand = load_certificate(args.candidate)
    cond = conditions(base, cand)  # before any replay or re-certification: a refusal costs nothing
    refused = refusal(cond, accepted)
    if refused:
        print("\n".join(refused))
        return 1
    notes = _conditions_notes(cond, base, cand, accepted)
    if loaded is not None:
        cand, problem, rep = replay(args, loaded, cand, proof)
        if problem:
            print(f"gate: FAIL ({problem})")
            return 1
        if rep is not None:
            cand_V = _sampler(cand, args.candidate, args.candidate)
    elif args.check:
        from certify.check import check  # the independent checker (a command may use it)

        rep = check(args.candidate, args.ckpt)
        print(rep.text())
        if rep.status != "valid":
            print(f"gate: FAIL (the candidate's proof is {rep.status})")
            return 1
        cand_V = _sampler(cand, args.candidate, args.ckpt)
    v_same, v_how = same_v(base, args.baseline, cand, args.candidate, args.ckpt, loaded)
    skip, level_notes = not_comparable(base, cand, v_same, v_how)
    if v_same and any(n in base.figures for n in V_LEVELS):
        notes.append(f"note: levels compared: {v_how}")
    notes += level_notes
    scale = {}
    if "box" in cond.differ:
        vb, vc = _box_volume(base.identity.get("box")), _box_volume(cand.identity.get("box"))
        if vb is not None and vc is not None:
            scale[Name.VOLUME] = (vb, vc)
            notes.append(f"note: the boxes differ: {Name.VOLUME} is compared as the certified volume, the fraction times "
                         f"the box's volume (baseline {vb:.6g}, candidate {vc:.6g}); the table shows volumes")
    if rep is not None:  # --check (a re-certified candidate is the gate's own: rep is None then)
        rel = rely(base, cand, rep, cand_V, _sampler(base, args.baseline, None), args.sample_seed)
        guarded = tuple(g for g in rel.guarded if g not in skip)
        rows = _merge(compare(rel.base, rel.cand, args.tolerance, guarded, skip, scale), rel)
        notes += rel.notes
    else:
        guarded = tuple(g for g in GUARDED if g not in skip)
        rows = compare(base, cand, args.tolerance, guarded, skip, scale)
        if not args.recertify:
            notes.append("note: the candidate's figures are compared as stated (no --check)")
    if not any(g in base.figures for g in guarded):
        notes.append(f"note: no size figure is compared ({', '.join(GUARDED)}: not in the baseline, not comparable or "
                     "not guarded): only evidence levels and missing figures are")
    print(table(rows))
    for note in notes + [f"note: {r.note}" for r in rows if r.note]:
        print(note)
    bad = [r for r in rows if r.problem]
    if bad:
        for r in bad:
            print(f"regression: {r.detail or f'{r.name}: {r.problem}'}")
        print(f"gate: FAIL ({len(bad)} regression(s): {', '.join(r.name for r in bad)})")
        return 1
    print("gate: pass")
    return 0


def _sampler(cert: Certificate, cert_path: str, ckpt: str | None):
    """:func:`level_sampler`, or why it cannot be built (a string)."""
    try:
        return level_sampler(cert, cert_path, ckpt)
    except (UsageError, OSError, ValueError, KeyError, TypeError) as err:
        return str(err).splitlines()[0] if str(err) else type(err).__name__


def is_checkpoint(path: str) -> bool:
    """A torch checkpoint (a zip archive) rather than a JSON certificate."""
    try:
        with open(path, "rb") as fh:
            return fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def embedded_of(path: str) -> tuple[object, Certificate | None, dict | None, str]:
    """The candidate checkpoint and its embedded certificate and proof arrays; (checkpoint, certificate,
    proof, problem), problem "" unless the certificate is stale (then certificate and proof are None)."""
    from train.checkpoint import StaleCertificate, embedded_certificate, load  # a command may read checkpoints

    ckpt = load(path)
    try:
        document, proof = embedded_certificate(ckpt)
    except StaleCertificate as err:
        return ckpt, None, None, str(err)
    cert = Certificate.from_document(document, f"{path} (embedded certificate)")
    print(f"embedded certificate bound to the checkpoint's V and pi (model sha256 {ckpt.meta['certificate']['model_sha256'][:12]}...)")
    return ckpt, cert, proof, ""


def replay(args: argparse.Namespace, ckpt, cert: Certificate, proof: dict | None) -> tuple[Certificate, str, object]:
    """The embedded certificate checked as the options ask; (certificate, problem, report) with problem
    "" when it may be compared and report certify.check's (``--check``; None otherwise, and for a
    re-certified candidate: its figures are the gate's own)."""
    rep = None
    if args.check:
        from certify.check import check

        with tempfile.TemporaryDirectory() as tmp:
            path = pathlib.Path(tmp) / "embedded.json"
            cert.proof_arrays = proof or None
            cert.identity["checkpoint"] = {**(cert.identity.get("checkpoint") or {}), "path": str(args.candidate),
                                           "sha256": ckpt.meta["sha256"]}
            cert.save(path)
            rep = check(path, args.candidate)
        print(rep.text())
        if rep.status != "valid":
            return cert, f"the candidate's embedded proof is {rep.status}", rep
    if args.recertify:
        fresh = recertify(ckpt, cert)
        rows = compare(cert, fresh, args.tolerance)
        over = [r for r in rows if r.problem]
        print("re-certified; the embedded certificate against the fresh one:")
        print(table(rows))
        if over:
            return fresh, f"the embedded certificate claims more than re-certification gives ({', '.join(r.name for r in over)})", None
        cert, rep = fresh, None
    return cert, "", rep


def settings_of(cls: type, data: dict):
    """A settings dataclass from its recorded dict (:func:`adaptcert.structure.structure`: nested and
    optional nested settings rebuilt from the fields' types). A setting this code no longer has is
    left out (the certificate's other settings still apply)."""
    return structure(cls, data, "identity.settings", ignore_unknown=True)


def recertify(ckpt, cert: Certificate) -> Certificate:
    """The checkpoint's closed loop certified afresh with the certificate's recorded settings."""
    from certify.api import CertifySettings, certify

    ident = cert.identity
    settings = settings_of(CertifySettings, dict(ident.get("settings") or {}))
    return certify(ckpt.V, ckpt.pi, ckpt.system, ident["xi"], box=ident.get("box"), time=ident.get("time", "continuous"),
                   dt=ident.get("dt"), D=ckpt.D, settings=settings)


if __name__ == "__main__":
    sys.exit(main())
