"""The product path is typed (issue #27 item 5): the run's summary and plan hold records, not bare
dicts or ``Any``, and every sink has the one ``Sink`` shape."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from pipelines import run_quality, run_sinks
from pipelines.reconstruct import _Sinks
from pipelines.run_plan import RunPlan
from pipelines.run_summary import RunSummary

# Mappings whose keys are open by nature: stage name -> seconds, output file name -> path.
OPEN_MAPPINGS = {"timings_s", "outputs"}


@pytest.mark.parametrize("record", [RunSummary, RunPlan])
def test_no_untyped_fields(record):
    for f in dataclasses.fields(record):
        ann = str(f.type).replace(" ", "")
        assert "Any" not in ann, f"{record.__name__}.{f.name}: {f.type}"
        if f.name not in OPEN_MAPPINGS:
            assert not ann.startswith("dict"), f"{record.__name__}.{f.name} is a bare dict: {f.type}"


def _sink_classes():
    names = {str(f.type).split("|")[0].strip() for f in dataclasses.fields(_Sinks)}
    return [getattr(run_sinks, n, None) or getattr(run_quality, n) for n in sorted(names)]


@pytest.mark.parametrize("cls", _sink_classes(), ids=lambda c: c.__name__)
def test_every_sink_has_the_one_shape(cls):
    assert isinstance(cls.stage, str) and cls.stage
    for method, params in (("consume", ["est"]), ("finish", ["surface"]), ("close", [])):
        sig = inspect.signature(getattr(cls, method))
        assert list(sig.parameters)[1:] == params, f"{cls.__name__}.{method}{sig}"

