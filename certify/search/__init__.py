"""The proof search: what :func:`certify.api.certify` runs to find a certificate.

:mod:`.lmi` (the LMI step: a local ellipsoid E), :mod:`.core` (the proven core), :mod:`.bab` and
:mod:`.decrease` (branch-and-bound of the decrease and positivity conditions), :mod:`.roa` (the level
search for the region of attraction), :mod:`.shell` (the shell proof in 7-12 states), :mod:`.faces`
(the box faces on ellipsoid slices), :mod:`.margins` (Proposition 2), :mod:`.reach` (reach boxes),
:mod:`.instability` (a proof that the linearisation is unstable), :mod:`.cubic`, :mod:`.ipopt`,
:mod:`.lyapunov` (a quadratic V from the linearisation), :mod:`.progress` (meters and box budgets) and
:mod:`.proof` (writes the proof file that :mod:`certify.check` replays). Nothing here is imported by
the checker.
"""
