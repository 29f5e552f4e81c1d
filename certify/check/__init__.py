"""python -m certify.check: replay a certificate's stored proof without the search code.

Example:
  python -m certify.check cert.json [--ckpt adapted.pt]
Reads the certificate, its proof file (``details.proof``: the ``.proof.npz`` beside it, sha256
checked) and the checkpoint (``--ckpt`` or the recorded path; refused when its sha256 is not the
certificate's), then re-checks, with its own float64 interval arithmetic (:mod:`certify.check_arith`,
outward rounding, plus the mean-value rule), every claim the certificate marks verified. Stored
partitions are bisection trees (:func:`tree_leaves`): the checker rebuilds their leaves, which tile
the tree's box by construction, requires that box to be the claim's, and re-bounds every leaf:

1. the LMI step: A = Df_cl(0) enclosed again, gamma = -lambda_max(A_z^T P + P A_z) (discrete:
   -lambda_max(A_d^T P A_d - P), A_d = I + dt A_z) and the Taylor remainder's Hessian bound
   recomputed, decay > 0 on E = {x^T P x <= c} inside the box, the ultimate set no larger than
   claimed, the stored decay margin no larger than recomputed (to 1e-4 gamma);
2. roa.rho0: on each leaf x^T P x < c (inside E) or V > rho0, or closed forms for a quadratic V;
3. the faces at rho (continuous time, S = {x in box : V <= rho}): on each face's leaves V > rho or
   the flow points strictly into the box;
4. the decrease on {rho0 <= V <= rho}: on each leaf V > rho, V < rho0, or Vdot + kappa V < 0
   (discrete: V(x+) - (1 - kappa) V(x) < 0 and x+ strictly inside the box, :func:`discrete_decrease_bounds`);
5. the proven core (:func:`check_core`): its boxes tile a box inside the region's that holds E_c =
   {x^T P x <= c} (closed form), each 'outside' box misses E_c, on each other box the Jacobian's
   enclosure (or its first-order model, 'taylor') meets the matrix condition by the checker's own
   rules (:mod:`certify.check_core`; discrete time: :func:`certify.check_core.discrete_rate`), the
   ultimate level from the checker's |f(0)|; a core clipped to the box also needs its faces
   (:func:`check_core_faces`); rho0's inclusion is then checked in that ellipsoid;
6. Proposition 2 (:func:`check_margins`): the checker's own bound of each sup over every leaf of
   its tree is at most the figure, then the verdict and the coarse bound;
7. the z-partitions (:mod:`certify.check_shell`): the shell proof of the decrease (x = W z) and the
   faces proven on their ellipsoid slices (x = x0 + E z), their coordinates' accuracy recomputed
   from V's matrix, each leaf contracted to the box and re-proven in z by the checker's own rules.
Before the claims: the parameters they rest on are range-checked (:func:`claim_parameters`: time,
dt > 0, kappa >= 0 and in discrete time < 1, the region definition; the box holds 0, the input
bounds are the plant's, xi names exactly its parameters), and the checker's reading of V and pi is
compared with the checkpoint's modules at sample states (:func:`agree`; every parameter and buffer
accounted for, :func:`_accounted`). In discrete time it also proves E inside S
(:func:`ellipsoid_in_level`: a step from {V <= rho0} lands in the invariant E); a verified rho at or
above the certificate's own falsified upper level, or a stored counterexample inside the ring, is
invalid; a reach target must be a set proven in the same run.
It prints one line per claim and then ``valid``, or ``invalid`` with the first failing leaf and a
state in it. ``valid`` means that every figure the certificate marks verified was re-derived in this
run (:attr:`Report.rederived`); otherwise ``incomplete``, naming each figure it did not re-derive (a
figure it proves only more weakly, a claim without a stored proof, a claim or figure it has no rule
for). ``--accept-incomplete`` makes ``incomplete`` exit 0.
Exit status 0 valid, 1 invalid or incomplete, 2 bad input (one line on stderr).

The checker's modules (this one, :mod:`certify.check_arith`, :mod:`certify.check_core`,
:mod:`certify.check_shell`, :mod:`certify.float32`) import none
of the search modules (roa, bab, bounds, graph, ops, intervals, jets, core, ...); importing the
package ``certify`` still loads them (``certify/__init__.py``), but none of their code runs in a
check (tests/check/test_check.py: both). It uses systems/ for the plant's dynamics (through its own
interval backend), the checkpoint loader for the weights, and re-implements V and pi for the
network types of train.nets (another module type is refused, naming it).

Modules: :mod:`.loop` (the checker's reading of V, pi and the plant), :mod:`.tree` (tree replay),
:mod:`.params` (the claims' parameters), :mod:`.claims` (one module per claim), :mod:`.verdict`
(:func:`check`), :mod:`.cli` (the command line), :mod:`.report` (:class:`Report`).
"""

from certify.certificate import load_certificate
from certify.check.claims.level import above_on_hyperplane, ellipsoid_in_level
from certify.check.claims.core import OUTSIDE
from certify.check.claims.margins import BALL, BOUNDED
from certify.check.cli import build_parser, main
from certify.check.loop import (Loop, agree, as_array, constant_jet, layers_of, load_loop, network, run_layers)
from certify.check.params import claim_parameters
from certify.check.report import Report
from certify.check.tree import (ABOVE, BELOW, LEAF_BASE, LINEAR, PROVEN, RULE_TEXT, by_parts, replay_tree, tiling_error,
                                tree_leaves, with_linear)
from certify.check.verdict import check

__all__ = ["ABOVE", "BALL", "BELOW", "BOUNDED", "LEAF_BASE", "LINEAR", "Loop", "OUTSIDE", "PROVEN", "RULE_TEXT", "Report",
           "above_on_hyperplane", "agree", "as_array", "build_parser", "by_parts", "check", "claim_parameters",
           "constant_jet", "ellipsoid_in_level", "layers_of", "load_certificate", "load_loop", "main", "network",
           "replay_tree", "run_layers", "tiling_error", "tree_leaves", "with_linear"]
