"""`sync_echo: auto` per interface (drivers/canopen/echo.py): the choice, checked against python-can
4.6's own sources, refused where the interface cannot do it, and on the interfaces this machine
has (python-can's virtual bus, the simulated bus served as socketcand) the chosen mode receives
the SYNC it sent, as drivers/bench/rig.py opens it."""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import can
import pytest

from drivers.bench.rig_can import NOTHING_FILTER
from drivers.canopen.echo import AUTO, UNSUPPORTED, auto_echo, resolve_echo

SYNC = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
# the echo of a frame on this machine comes within a millisecond; 2 s is a generous budget for a
# loaded 2-core machine, and "nothing came" waits 0.3 s (hundreds of times the echo's delay)
ECHO_BUDGET_S = 2.0
NOTHING_S = 0.3


@pytest.mark.parametrize(
    "interface, mode",
    [
        ("socketcan", "second_bus"),
        ("pcan", "own"),
        ("kvaser", "own"),
        ("socketcand", "second_bus"),
        ("virtual", "second_bus"),
        ("ixxat", "own"),  # any other interface [A]
    ],
)
def test_auto_resolves_to_a_mode_the_interface_supports(interface, mode):
    assert auto_echo(interface) == mode == resolve_echo(interface, "auto")
    assert (interface, mode) not in UNSUPPORTED


def _source(interface_module: str) -> str:
    spec = importlib.util.find_spec(f"can.interfaces.{interface_module}")
    assert spec is not None and spec.origin is not None
    return Path(spec.origin).read_text(encoding="utf-8")


def test_the_choices_follow_python_cans_sources():
    """'own' only where python-can's interface takes receive_own_messages and does something
    with it; socketcand's client never mentions it (so 'own' is refused there)."""
    assert "PCAN_ALLOW_ECHO_FRAMES" in _source("pcan.pcan")
    assert 'kwargs.get("receive_own_messages"' in _source("kvaser.canlib")
    assert "CAN_RAW_RECV_OWN_MSGS" in _source("socketcan.socketcan")
    assert "receive_own_messages" not in _source("socketcand.socketcand")
    for interface, mode in AUTO.items():
        if mode == "own":
            mod = {"pcan": "pcan.pcan", "kvaser": "kvaser.canlib"}[interface]
            assert "receive_own_messages" in _source(mod), interface


@pytest.mark.parametrize("interface, mode", sorted(UNSUPPORTED))
def test_a_mode_the_interface_cannot_do_is_refused_saying_what_to_use(interface, mode):
    with pytest.raises(ValueError) as e:
        resolve_echo(interface, mode)
    msg = str(e.value)
    assert f"sync_echo {mode}" in msg and interface in msg and "use sync_echo:" in msg
    assert resolve_echo(interface, "auto") != mode


# --------------------------------------------------------------------------------------------
# on a bus: the SYNC seen back


def _echo_of_sync(kwargs: dict, mode: str) -> can.Message | None:
    """Open the network's bus and the SYNC's as drivers/bench/rig.py does for `mode`, send one
    SYNC, and return the SYNC the network's bus receives (None: the line quiet for NOTHING_S)."""
    net = can.Bus(**kwargs, **({"receive_own_messages": True} if mode == "own" else {}))
    sync = net if mode == "own" else can.Bus(**kwargs, can_filters=NOTHING_FILTER)
    try:
        time.sleep(0.05)  # (socketcand: the server binds a new client's port just after "ok")
        sync.send(SYNC)
        end = time.monotonic() + ECHO_BUDGET_S
        while time.monotonic() < end:
            m = net.recv(NOTHING_S)
            if m is None:
                return None
            if m.arbitration_id == 0x80:
                return m
        return None
    finally:
        if sync is not net:
            sync.shutdown()
        net.shutdown()


@pytest.mark.parametrize("mode", ["second_bus", "own"])
def test_virtual_bus_receives_the_sync_echo(mode):
    got = _echo_of_sync({"interface": "virtual", "channel": f"echo-{mode}"}, mode)
    assert got is not None and got.dlc == 0
    assert auto_echo("virtual") == "second_bus"


def test_socketcand_auto_receives_the_sync_echo_and_own_would_not(served_hub):
    """The chosen mode (a second connection) sees the SYNC; one connection with
    receive_own_messages sees nothing, which is why the rig file refuses it."""
    assert auto_echo("socketcand") == "second_bus"
    got = _echo_of_sync(served_hub, "second_bus")
    assert got is not None and got.dlc == 0
    assert _echo_of_sync(served_hub, "own") is None
