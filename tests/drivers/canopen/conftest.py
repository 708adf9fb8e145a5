"""Fixtures of the CAN tests shared by several modules."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.fixture
def served_hub() -> Iterator[dict]:
    """An empty simulated bus served as socketcand on 127.0.0.1: python-can's Bus keyword
    arguments for it."""
    from drivers.canopen.sim.hub import CanHub
    from drivers.canopen.sim.socketcand import SocketcandServer

    hub = CanHub(name="meha")
    server = SocketcandServer(hub, bus_name="meha")
    try:
        yield dict(server.python_can_kwargs())
    finally:
        server.close()
        hub.close()
