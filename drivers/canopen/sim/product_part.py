"""A part of a simulated product's CANopen node that takes the node's hooks (drivers/canopen/sim/
cia301.py `Node.add_part`): what several products share, owned by each, not a base class."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

from drivers.canopen.sim.od import OdEntry, Value

__all__ = ["ProductPart"]


class ProductPart(Protocol):
    """A part of a product that takes the node's hooks (e.g. a pressure transmitter's CiA 404
    input, drivers/canopen/sim/pressure_nodes.py): the node calls each of its `parts` from the
    hook of the same name, under its lock, before anything the product adds."""

    process_keys: frozenset[tuple[int, int]]

    def refresh(self, sample: Mapping[str, float]) -> None: ...

    def check_write(self, entry: OdEntry, value: Value) -> None: ...

    def after_write(self, entry: OdEntry, value: Value) -> None: ...

    def on_reset(self, application: bool) -> None: ...

    def on_boot(self) -> None: ...
