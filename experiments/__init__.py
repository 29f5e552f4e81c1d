"""adaptcert experiments: the layer above systems, train and certify that runs the paper's
experiments (``experiments.paper``: one function per cached unit) and schedules them
(``experiments.schedule``: the unit, its cache entry, the source fingerprint, the process pool).
``python -m experiments.run`` runs them and renders the report."""
