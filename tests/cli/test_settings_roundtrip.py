"""Settings round-trip losslessly through plain data (adaptcert.structure), and the gate rebuilds a
certificate's recorded settings, nested optional settings included."""

from __future__ import annotations

import dataclasses
import importlib
import json

import pytest

from adaptcert.structure import structure, unstructure
from tests.helpers import ROOT

MODULES = ["certify.api", "certify.search.bab", "certify.search.core", "certify.search.lmi", "certify.search.roa",
           "certify.search.shell.problem", "certify.search.faces", "certify.search.margins", "certify.search.reach",
           "certify.sweep", "train.settings"]


def _settings_classes() -> list[type]:
    out = {}
    for m in MODULES:
        mod = importlib.import_module(m)
        for name, obj in vars(mod).items():
            if name.endswith("Settings") and dataclasses.is_dataclass(obj) and isinstance(obj, type):
                out[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [out[k] for k in sorted(out)]


CLASSES = _settings_classes()


def _through_json(s):
    return json.loads(json.dumps(unstructure(s)))


def test_the_settings_classes_are_found():
    names = {c.__name__ for c in CLASSES}
    assert {"CertifySettings", "RoASettings", "ReachSettings", "MarginSettings", "TrainSettings", "BaBSettings"} <= names


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_defaults_round_trip(cls):
    s = cls()
    assert structure(cls, _through_json(s)) == s


def test_a_nested_optional_setting_round_trips_as_its_dataclass():
    """CertifySettings.reach defaults to None; set, it must come back a ReachSettings, not a dict."""
    from certify.api import CertifySettings
    from certify.search.reach import ReachSettings

    s = CertifySettings(reach=ReachSettings(max_boxes=123), margins=None)
    back = structure(CertifySettings, _through_json(s))
    assert back == s
    assert isinstance(back.reach, ReachSettings) and back.reach.max_boxes == 123 and back.margins is None


def test_changed_values_round_trip():
    from certify.api import CertifySettings

    d = _through_json(CertifySettings())
    d["roa"]["seed"] = 7
    d["margins"]["domain_scale"] = 0.25
    back = structure(CertifySettings, d)
    assert back.roa.seed == 7 and back.margins.domain_scale == 0.25
    assert unstructure(back) == d


def test_an_unknown_setting_is_refused_by_name():
    from certify.api import CertifySettings

    d = _through_json(CertifySettings())
    d["roa"]["no_such_setting"] = 1
    with pytest.raises(ValueError, match="no_such_setting"):
        structure(CertifySettings, d)
    assert structure(CertifySettings, d, ignore_unknown=True) == CertifySettings()


def test_the_gate_rebuilds_recorded_settings_with_their_types():
    from certify.api import CertifySettings
    from certify.certificate import load_certificate
    from certify.gate import settings_of
    from certify.search.margins import MarginSettings

    cert = load_certificate(ROOT / "configs/ci/baseline.json")
    s = settings_of(CertifySettings, cert.identity["settings"])
    assert isinstance(s, CertifySettings) and isinstance(s.margins, MarginSettings)
    assert unstructure(s) == cert.identity["settings"]  # (the baseline was made by this code: nothing lost)
    recorded = dict(cert.identity["settings"], reach=unstructure(__import__("certify.search.reach", fromlist=["x"]).ReachSettings()))
    assert dataclasses.is_dataclass(settings_of(CertifySettings, recorded).reach)
