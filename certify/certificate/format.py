"""The proof file's format, as data: the codes that the search writes (:mod:`certify.search.proof`)
and the checker reads (:mod:`certify.check`). Nothing here computes; both sides import these tables,
so that a rule code means the same thing to each (docs/certificate.md).

A recorded bisection tree is one uint8 per node, breadth-first: a split dimension (< LEAF_BASE) or
LEAF_BASE + the rule that closed the leaf.
"""

from __future__ import annotations

#: the version of ``details.proof``
FORMAT = 1
#: the first leaf code of a recorded tree (codes below it are split dimensions)
LEAF_BASE = 250

#: why branch-and-bound closed a leaf: level(X) > rho, level(X) < rho0, or sup g(X) < -margin;
#: "linear": any of the three, by the linear-relaxation bounds (method "linear", certify.bounds.linear)
LEAF_RULES = {"above": 0, "below": 1, "proven": 2, "linear": 3}
#: the rule that closed a box of the proven core: outside E_c, the Jacobian's interval enclosure, its
#: first-order (Taylor) model
CORE_RULES = {"outside": 0, "interval": 1, "taylor": 2}
#: why a leaf (a z-box of a face's ellipsoid slice) was closed
FACE_RULES = {"above": 0, "outside": 1, "proven": 2}
#: why a leaf (a z-box) of the shell proof was closed; ``saturation``: by the saturation split's bound
SHELL_RULES = {"above": 0, "below": 1, "proven": 2, "outside": 3, "saturation": 4}
#: why a box of a Proposition-2 sup's tree was closed: kept with its upper bound, wholly inside the
#: open ball |x| < r, wholly outside S (V > rho), or wholly inside the open ellipsoid {x^T P x < c}
SUP_RULES = {"bounded": 0, "ball": 1, "outside_S": 2, "inside_E": 3}

#: the names of the proofs in certificates (``BaBResult.method``)
SHELL_METHOD = "shell-ratio"
FACE_METHOD = "face-slice"
#: how rho0's inclusion was proven: V quadratic in closed form, V's own LMI ellipsoid, the core's
CLOSED_FORM = "closed_form_quadratic"
OWN_ELLIPSOID = "own_ellipsoid_quadratic"
CORE = "core_ellipsoid"
