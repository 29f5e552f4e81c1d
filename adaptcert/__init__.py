"""adaptcert: the package that holds the shared plumbing and the ``adaptcert`` console command.

The library lives in the top-level packages ``systems`` (plants), ``train`` (learning),
``certify`` (proofs) and ``reports`` (HTML). This package's :mod:`adaptcert.plumbing` is imported
by all of them and imports none of them; :mod:`adaptcert.cli` sits above all of them.
"""

__version__ = "0.1.0"
