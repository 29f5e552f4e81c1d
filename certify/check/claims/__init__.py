"""One module per claim of a certificate, each re-derived by the checker's own arithmetic.

:mod:`.lmi`, :mod:`.core` (with :mod:`.core_rules`), :mod:`.level` (inner, faces, decrease),
:mod:`.margins` (Proposition 2), :mod:`.shell` and :mod:`.sat` (z-partitions), :mod:`.reach`.
"""
