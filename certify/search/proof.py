"""The proof file of a certificate: what its ``verified`` claims stand on, for :mod:`certify.check`.

Branch-and-bound proofs are partitions, stored in any dimension as their bisection tree
(``key.root``: the tree's box [lo, hi]; ``key.tree``: one uint8 per node, breadth-first, a split
dimension or LEAF_BASE + the rule that closed the leaf, :data:`certify.search.bab.LEAF_RULES`): the
checker rebuilds the leaves, which tile the root by construction. Stored so: the decrease on
{rho0 <= V <= rho} (continuous or discrete time), each box face at rho, {V <= rho0} inside E, the
faces of a core clipped to the box (at V's level rho_f), and each of Proposition 2's verified sups
(leaf rules :data:`certify.search.margins.SUP_RULES`, with the quadrature nodes and weights of fbar). The
shell proof of the decrease (certify.search.shell) and the faces proven on their ellipsoid slices
(certify.search.faces) are z-partitions: their coordinates (``decrease.W``, a stack's inner shells under
``decrease.partK``; ``faceK.x0``, ``faceK.E``),
and a bisection tree of z-boxes whose splits also store their cut (``key.cuts``,
:class:`certify.search.shell.ZTree`), with the rules of :data:`certify.search.shell.SHELL_RULES` and
:data:`certify.search.faces.FACE_RULES` (certify.check.claims.shell replays them). The
LMI step is its matrix P (x coordinates) and the margins it checked; a quadratic V's closed forms
need only its matrix, which the checker takes from the checkpoint. The proven core (certify.search.core,
continuous or discrete) is its matrix P, and its boxes with the rule that closed each
(:data:`certify.search.core.CORE_RULES`: 'outside' E_c, the Jacobian's 'interval', its first-order
'taylor' model) and the rate gamma_b; the record says whether pi's affine nodes were clipped to
their range over E_c (``refine``) and whether the core is clipped to the box. The arrays go into a
compressed ``.npz`` beside the certificate (plain numeric arrays, read back with
``allow_pickle=False``); ``details.proof`` names the file, its sha256 and, per claim, what the
arrays mean.

Format 1 (``details.proof``)::

    {"format": 1, "file": "cert.proof.npz", "sha256": "...", "arithmetic": {...},
     "claims": {"lmi": {...}, "core": {..., "faces": {"rho_f": ..., "faces": [...]}}, "inner": {...},
                "faces": [{...}, ...], "decrease": {...}, "margins": {"sups": {...}, ...}},
     "not_recorded": ["why", ...]}
"""

from __future__ import annotations

import math

import numpy as np

from certify.certificate.format import CORE_RULES, FACE_RULES, LEAF_BASE, LEAF_RULES, SHELL_RULES, SUP_RULES
from certify.search.bab import BaBResult
from certify.search.faces import METHOD as FACE_SLICE
from certify.search.roa import CLOSED_FORM, CORE, OWN_ELLIPSOID, RoAResult
from certify.certificate.format import FORMAT



def _leaves(arrays: dict, key: str, r: BaBResult | None) -> int | None:
    """Store r's bisection tree under ``key`` (``key.root``: its box as [lo, hi], ``key.tree``: the
    uint8 codes of :attr:`certify.search.bab.BaBResult.tree`); the number of leaves, or None when r
    recorded none."""
    if r is None or r.tree is None or r.status != "verified":
        return None
    lo, hi, codes = r.tree
    arrays[f"{key}.root"] = np.stack([lo.reshape(-1).numpy(), hi.reshape(-1).numpy()]).astype(np.float64)
    arrays[f"{key}.tree"] = np.asarray(codes, dtype=np.uint8)
    return int((arrays[f"{key}.tree"] >= LEAF_BASE).sum())


def _z_partition(arrays: dict, key: str, z_tree: tuple) -> int:
    """Store a z-partition (:meth:`certify.search.shell.ZTree.result`) under ``key``: ``key.root`` its box
    as [lo, hi], ``key.tree`` the uint8 codes, ``key.cuts`` the float64 cut of each split node
    (breadth-first); the number of leaves."""
    lo, hi, codes, cuts = z_tree
    arrays[f"{key}.root"] = np.stack([np.asarray(lo).reshape(-1), np.asarray(hi).reshape(-1)]).astype(np.float64)
    arrays[f"{key}.tree"] = np.asarray(codes, dtype=np.uint8)
    arrays[f"{key}.cuts"] = np.asarray(cuts, dtype=np.float64)
    return int((arrays[f"{key}.tree"] >= LEAF_BASE).sum())


def _shell_decrease(arrays: dict, r) -> dict | None:
    """The shell proof of the decrease (certify.search.shell, method shell-ratio): its coordinates x = W z
    (``decrease.W``) and its z-partition; a stack's inner shells (certify.search.shell.prove_stacked) under
    ``decrease.partK`` in the same form, listed innermost first in ``parts`` (each with its own rho0 and
    rho: their union with the outermost shell is the claim); None when it recorded none."""
    if getattr(r, "z_tree", None) is None or r.status != "verified":
        return None
    inner = list(getattr(r, "parts", []) or [])
    if any(getattr(p, "z_tree", None) is None or p.status != "verified" for p in inner):
        return None
    out = _shell_part(arrays, "decrease", r)
    if inner:
        out["parts"] = [_shell_part(arrays, f"decrease.part{k}", p) for k, p in enumerate(inner)]
        out["shell_rho0"] = r.shell_rho0  # the outermost shell's own inner level
    return out


def _shell_part(arrays: dict, key: str, r) -> dict:
    """One shell of the decrease proof under ``key`` (``key.W``, its z-partition, ``key.cubic.*``)."""
    arrays[f"{key}.W"] = np.asarray(r.W, dtype=np.float64)
    n = _z_partition(arrays, key, r.z_tree)
    out = {"key": key, "n_leaves": n, "rho": r.rho, "rho0": r.rho0, "method": r.method, "margin": r.margin,
           "coordinates": f"x = W z ({key}.W); the tree's boxes are z-boxes, cut at {key}.cuts",
           "rules": dict(SHELL_RULES)}
    cub = getattr(r, "cubic", None)
    if cub is not None:  # the cubic curvature bound (certify.search.cubic, certify.kernels.cubic) and its SOS certificate
        arrays[f"{key}.cubic.d"] = np.asarray(cub.d, dtype=np.float64)
        arrays[f"{key}.cubic.G"] = np.asarray(cub.G, dtype=np.float64)
        arrays[f"{key}.cubic.lam"] = np.asarray(cub.lam, dtype=np.float64)
        out["cubic"] = {"s1": float(cub.s1), "t": float(cub.t), "proven_margin": float(cub.proven),
                        "claim": f"z^T diag(m) z + c(z) <= z^T diag(d) z on |z| <= s1 ({key}.cubic.d; SOS: .G, .lam)"}
    return out


def _face_slice(arrays: dict, key: str, d: int, value: float, r) -> dict | None:
    """A face proven on its ellipsoid slice (certify.search.faces, method face-slice): its coordinates
    x = x0 + E z (``key.x0``, ``key.E``) and its z-partition (none for an empty slice); None when
    it recorded none."""
    if r.status != "verified" or r.x0 is None or (r.z_tree is None and math.isfinite(r.R)):
        return None
    arrays[f"{key}.x0"] = np.asarray(r.x0, dtype=np.float64)
    arrays[f"{key}.E"] = np.asarray(r.E, dtype=np.float64)
    entry = {"key": key, "dim": int(d), "value": float(value), "margin": r.margin, "method": r.method,
             "coordinates": f"x = x0 + E z ({key}.x0, {key}.E)", "rules": dict(FACE_RULES)}
    if r.z_tree is None:  # the slice {x_d = b, V <= rho} is empty
        return {**entry, "empty": True, "n_leaves": 0}
    return {**entry, "n_leaves": _z_partition(arrays, key, r.z_tree)}


def _margins(arrays: dict, claims: dict, margins) -> None:
    """Proposition 2's verified sups: per sup its bisection tree over the domain (leaves 'bounded',
    or 'ball': inside |x| < r), the bound (the max of the leaves' upper bounds), and the quadrature
    nodes xi_k and weights w_k of fbar (certify.search.margins)."""
    from certify.search.margins import SUPS

    sups = {}
    for q in SUPS:
        s = margins.sups[q]
        if s.tree is None or not np.isfinite(s.verified):
            continue
        lo, hi, codes = s.tree
        arrays[f"margins.{q}.root"] = np.stack([lo.numpy(), hi.numpy()]).astype(np.float64)
        arrays[f"margins.{q}.tree"] = np.asarray(codes, dtype=np.uint8)
        sups[q] = {"key": f"margins.{q}", "bound": s.verified, "n_leaves": int((codes >= LEAF_BASE).sum())}
    if not sups:
        return
    arrays["margins.xis"] = np.asarray(margins.xis, dtype=np.float64)
    arrays["margins.w"] = np.asarray(margins.weights, dtype=np.float64)
    claims["margins"] = {"sups": sups, "rules": dict(SUP_RULES), "domain": margins.domain, "radius": margins.radius,
                         "method": margins.method, "mean_dynamics": margins.mean_dynamics, "region": margins.region}


def proof_of(roa: RoAResult, arithmetic: dict | None = None, margins=None) -> tuple[dict, dict[str, np.ndarray]] | None:
    """(the ``details.proof`` entry without file and sha256, the arrays), or None when neither the
    region of attraction nor Proposition 2 (``margins``, certify.search.margins.Margins) verified anything."""
    arrays: dict[str, np.ndarray] = {}
    claims: dict = {}
    missing: list[str] = []
    if margins is not None:
        _margins(arrays, claims, margins)
    if roa.status != "verified" or roa.local is None or roa.local.P is None:
        if not claims:
            return None
        return {"format": FORMAT, "rules": dict(LEAF_RULES), "claims": claims, "not_recorded": missing,
                "arithmetic": arithmetic or {"pi": "real", "V": "real"}}, arrays
    lmi = roa.local
    arrays["lmi.P"] = np.asarray(lmi.P, dtype=np.float64)
    claims["lmi"] = {"c": lmi.c, "decay": lmi.decay, "remainder_M": lmi.remainder_M, "offset": lmi.offset,
                     "ultimate_c": lmi.ultimate_c, "time": lmi.time}
    core = roa.core
    if core is not None and core.status == "verified" and core.proof is not None:
        rec = core.proof
        arrays["core.P"] = np.asarray(core.P, dtype=np.float64)
        arrays["core.lo"] = rec["lo"].numpy().astype(np.float64)
        arrays["core.hi"] = rec["hi"].numpy().astype(np.float64)
        arrays["core.rule"] = rec["rule"].numpy().astype(np.int8)
        arrays["core.rate"] = rec["rate"].numpy().astype(np.float64)
        claims["core"] = {"c": core.c, "gamma": core.decay, "ultimate_c": core.ultimate_c, "offset": core.offset,
                          "time": core.time, "n_boxes": int(rec["lo"].shape[0]), "rules": dict(CORE_RULES),
                          "refine": bool(rec["refine"]), "taylor": bool(rec["taylor"]), "clipped": bool(core.clipped)}
        if core.clipped:  # K = {x in box : x^T P x <= c}: invariant by the face proofs at rho_f
            faces_rec = rec.get("faces")
            if faces_rec is None:
                missing.append("core.ellipsoid_c: clipped to the box, but its face proofs are not recorded")
            else:
                rho_f, bnd = faces_rec
                stored = []
                for k, (d, value, r) in enumerate(bnd.proofs):
                    m = _leaves(arrays, f"core.face{k}", r)
                    if m is None:
                        missing.append(f"core.ellipsoid_c: the face x_{d} = {value} proof is not recorded")
                        continue
                    stored.append({"key": f"core.face{k}", "dim": int(d), "value": float(value), "n_leaves": m})
                claims["core"]["faces"] = {"rho_f": rho_f, "faces": stored}
    in_core = roa.inner is not None and roa.inner.method == CORE
    if in_core and "core" not in claims:
        missing.append("roa.rho0 lies in the proven core (certify.search.core), whose box proof is not recorded")
    ell = "core" if in_core else "lmi"
    if roa.inner is not None and in_core and "core" not in claims:
        pass  # (listed as missing above)
    elif roa.inner is not None:
        n = _leaves(arrays, "inner", roa.inner)
        if n is not None:
            claims["inner"] = {"n_leaves": n, "level": f"x^T P x (P: {ell}.P)", "ellipsoid": ell, "rho0_bab": roa.inner.rho0,
                               "method": roa.inner.method, "margin": roa.inner.margin}
        elif roa.inner.method in (CLOSED_FORM, OWN_ELLIPSOID) or (in_core and roa.inner.n_boxes == 0):
            claims["inner"] = {"closed_form": roa.inner.method, "level": f"x^T P x (P: {ell}.P)", "ellipsoid": ell}
        else:
            missing.append(f"roa.rho0: proven by {roa.inner.method}, not recorded as a partition")
    if roa.decrease is not None:
        n = _leaves(arrays, "decrease", roa.decrease)
        shell = _shell_decrease(arrays, roa.decrease) if n is None else None
        if shell is not None:
            claims["decrease"] = shell
        elif n is None:
            missing.append(f"roa.rho: the decrease proof ({roa.decrease.method}) is not recorded as a tree")
        else:
            claims["decrease"] = {"n_leaves": n, "rho": roa.decrease.rho, "rho0": roa.decrease.rho0,
                                  "method": roa.decrease.method, "margin": roa.decrease.margin}
        faces = []
        for k, (d, value, r) in enumerate(roa.boundary.proofs if roa.boundary is not None else []):
            if r.method == FACE_SLICE:
                entry = _face_slice(arrays, f"face{k}", d, value, r)
                if entry is not None:
                    faces.append(entry)
                    continue
            m = _leaves(arrays, f"face{k}", r)
            if m is None:
                missing.append(f"roa.rho: the face x_{d} = {value} proof ({r.method}) is not recorded")
                claims.setdefault("faces_unrecorded", []).append({"dim": int(d), "value": float(value), "method": r.method})
                continue
            faces.append({"key": f"face{k}", "dim": int(d), "value": float(value), "n_leaves": m, "margin": r.margin})
        claims["faces"] = faces
    return {"format": FORMAT, "rules": dict(LEAF_RULES), "claims": claims, "not_recorded": missing,
            "arithmetic": arithmetic or {"pi": "real", "V": "real"}}, arrays
