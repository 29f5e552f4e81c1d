"""Proposition 2 is a continuous-time statement: a discrete-time certificate carries no margin
figure, and says why (details.margins.skipped, the report's margins section)."""

from __future__ import annotations

import dataclasses

from certify.certificate import Name, load_certificate
from certify.search.margins import MarginSettings
from tests.helpers.certificates import DISCRETE_SETTINGS, certificate


def test_a_discrete_time_certificate_has_no_continuous_time_margins(tmp_path):
    settings = dataclasses.replace(DISCRETE_SETTINGS, margins=MarginSettings(n_samples=64, max_boxes=500, time_limit=1e9))
    path = certificate(tmp_path / "d.json", settings, "discrete")
    cert = load_certificate(path)
    assert cert.identity["time"] == "discrete"
    assert not [k for k in cert.figures if k.startswith("margins.")]
    assert "discrete" in cert.details["margins"]["skipped"] and Name.RHO in cert.figures

    from reports.certificate import render

    assert "Proposition 2 is stated for continuous time" in render(cert)
