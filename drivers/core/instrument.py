"""The `Instrument` Protocol: what every instrument driver offers the rig, so the rig's status and
`rig devices` can be loops over instruments instead of one paragraph per instrument.

* `identify()`: one line naming the instrument as it names itself (``*IDN?``, type and revisions,
  the CANopen identity object ...); raises the driver's typed errors when it does not answer.
* `describe()`: its present state and readings, as rows (name, value, units); units "" where a
  value has none (a state, a count, a name).
* `safe_off()`: put it in its safe state (output off, relay open); an instrument that drives
  nothing has nothing to do.
* `close()`: release what the driver itself opened (its port); a CAN sensor's network is its
  master's, so it has nothing of its own to close.

tests/drivers/test_all_instruments.py checks every instrument driver against it.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable


class Row(NamedTuple):
    """One line of `Instrument.describe()`."""

    name: str
    value: float | int | str | bool
    units: str = ""


@runtime_checkable
class Instrument(Protocol):
    """An instrument driver as the rig uses it (see the module docstring)."""

    name: str

    def identify(self) -> str: ...

    def describe(self) -> list[Row]: ...

    def safe_off(self) -> None: ...

    def close(self) -> None: ...
