"""Trusted kernels: the small pieces of sound arithmetic that the checker and the search both use.

Each is written without the search's bound machinery (numpy only) and has its own oracle test:
:mod:`.arith` (the checker's outward-rounded float64 intervals and jets; tests/kernels/test_check_arith_oracle.py
against arb balls), :mod:`.cubic` (the cubic-remainder margin; tests/kernels/test_cubic.py), :mod:`.float32`
(the deployed float32 error of pi; tests/check/test_soundness.py) and :mod:`.quadform` (V's matrix P read
from a record).
"""
