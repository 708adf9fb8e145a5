"""Every instrument driver conforms to drivers.core.instrument.Instrument (after PyMeasure's
tests/instruments/test_all_instruments.py): found by walking the driver modules, checked member by
member, then each instrument of the built-in simulated rig identified, described, switched off."""

from __future__ import annotations

import importlib
import inspect
import math

import pytest

from drivers.canopen.sensors import CanopenSensor
from drivers.core.instrument import Instrument, Row

#: the modules holding instrument drivers (a new instrument's driver module goes here)
DRIVER_MODULES = (
    "drivers.siggen.driver",
    "drivers.amplifier.driver",
    "drivers.flowmeter.driver",
    "drivers.canopen.pressure",
    "drivers.canopen.position",
    "drivers.canopen.current_monitor",
)
MEMBERS = ("identify", "describe", "safe_off", "close")


def _instrument_classes() -> list[type]:
    """The concrete instrument classes defined in DRIVER_MODULES: those with a safe state or an
    identity (every driver class but the readings' dataclasses and helpers), CAN sensors but
    their abstract base."""
    found = []
    for name in DRIVER_MODULES:
        mod = importlib.import_module(name)
        for _, cls in inspect.getmembers(mod, inspect.isclass):
            if cls.__module__ != name or cls is CanopenSensor:
                continue
            if (
                issubclass(cls, CanopenSensor)
                or hasattr(cls, "safe_off")
                or hasattr(cls, "identify")
            ):
                found.append(cls)
    return found


CLASSES = _instrument_classes()


def _params(fn) -> list[str]:
    return [p.name for p in inspect.signature(fn).parameters.values() if p.name != "self"]


def test_every_instrument_is_found():
    names = {c.__name__ for c in CLASSES}
    assert names >= {
        "SignalGenerator",
        "Amplifier",
        "FlowMeter",
        "PressureTransducer",
        "PositionSensor",
        "CurrentMonitor",
    }, names


@pytest.mark.parametrize("cls", CLASSES, ids=[c.__name__ for c in CLASSES])
@pytest.mark.parametrize("member", MEMBERS)
def test_every_member_with_the_protocols_parameters(cls, member):
    assert callable(getattr(cls, member, None)), f"{cls.__name__} has no {member}()"
    assert _params(getattr(cls, member)) == _params(getattr(Instrument, member)), member


@pytest.fixture(scope="module")
def sim_rig():
    from drivers.bench.rig import Rig

    with Rig.open(fast=True) as rig:
        yield rig


def test_the_rig_holds_every_kind_of_instrument(sim_rig):
    kinds = {type(i) for i in sim_rig.instruments().values()}
    assert kinds == set(CLASSES), kinds ^ set(CLASSES)


def test_each_identifies_and_describes_itself_in_rows(sim_rig):
    for name, inst in sim_rig.instruments().items():
        assert isinstance(inst, Instrument), name
        ident = inst.identify()
        assert isinstance(ident, str) and ident.strip(), name
        rows = inst.describe()
        assert rows and all(isinstance(r, Row) for r in rows), (name, rows)
        for r in rows:
            assert isinstance(r.name, str) and r.name and isinstance(r.units, str), (name, r)
            assert isinstance(r.value, (float, int, str, bool)), (name, r)
    described = sim_rig.describe()
    assert list(described) == list(sim_rig.instruments())
    units = sim_rig.channels
    for sensor in sim_rig.can.sensors:  # a sensor's rows are its channels, in SI
        rows = described[sensor.name]
        assert [r.name for r in rows] == [c for c, _ in sensor.channels]
        assert all(r.units == units[r.name] and math.isfinite(float(r.value)) for r in rows)


def test_safe_off_leaves_each_off(sim_rig):
    sim_rig.generator.output(True)
    for inst in sim_rig.instruments().values():
        inst.safe_off()
    rows = sim_rig.describe()
    assert dict((r.name, r.value) for r in rows["generator"])["output_on"] is False
    assert dict((r.name, r.value) for r in rows["amplifier"])["enabled"] is False
