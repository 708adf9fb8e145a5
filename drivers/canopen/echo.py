"""How the CAN master sees its own SYNC, per python-can interface (rig file ``can.sync_echo``).

The master reads its SYNC back in bus order (drivers/canopen/master.py): either the SYNC goes out
on a second bus opened on the same channel, whose frames the network's bus receives like any
node's (``second_bus``), or on the network's one bus opened with python-can's
``receive_own_messages=True`` (``own``). Which of the two an interface supports, read in
python-can 4.6's sources (can/interfaces/...):

* socketcan: two raw sockets on one interface; the kernel loops a frame sent on one back to the
  other sockets (``local_loopback=True``, CAN_RAW_LOOPBACK, the default); ``receive_own_messages``
  sets CAN_RAW_RECV_OWN_MSGS. Both work: ``second_bus`` (as the rig always did).
* pcan: PCAN-Basic initialises a channel once (a second ``Initialize`` of PCAN_USBBUS1 in the same
  process is refused); ``receive_own_messages`` sets PCAN_ALLOW_ECHO_FRAMES. Only ``own``.
* kvaser: ``receive_own_messages`` switches the read handle's local TX echo on
  (canIOCTL_SET_LOCAL_TXECHO); without it (or ``single_handle``) python-can's docstring says the
  bus does not receive what other handles on the computer send, so a second bus's SYNC would not
  be seen [I]. ``own``.
* socketcand: python-can's client takes no ``receive_own_messages`` (it is dropped with the other
  unknown keywords) and the server's raw socket does not echo its own frames; a second TCP
  connection is a second socket on the server, which the kernel loops back to: ``second_bus``.
* virtual: a frame sent on one bus goes to every other bus of the channel
  (``receive_own_messages`` adds the sender): both work, ``second_bus``.
* any other interface: ``own`` [A]: an adapter on USB or a serial line usually allows one handle
  per channel; check that python-can's interface has ``receive_own_messages`` (where it has not,
  the keyword is dropped and the master never sees its SYNC).
"""

from __future__ import annotations

from typing import Literal

EchoMode = Literal["second_bus", "own"]

#: interface -> the mode `sync_echo: auto` resolves to (the reasons: the module docstring)
AUTO: dict[str, EchoMode] = {
    "socketcan": "second_bus",
    "pcan": "own",
    "kvaser": "own",
    "socketcand": "second_bus",
    "virtual": "second_bus",
}
OTHER: EchoMode = "own"  # [A] an interface not in AUTO

#: (interface, mode) an interface cannot do -> why, and what to use
UNSUPPORTED: dict[tuple[str, str], str] = {
    ("pcan", "second_bus"): "PCAN-Basic opens a channel once per process, so a second bus on "
    "it is refused; use sync_echo: own (receive_own_messages) or auto",
    ("socketcand", "own"): "python-can's socketcand client never receives its own frames; "
    "use sync_echo: second_bus (a second connection) or auto",
}


def auto_echo(interface: str) -> EchoMode:
    """The mode `sync_echo: auto` takes on `interface`."""
    return AUTO.get(interface, OTHER)


def resolve_echo(interface: str, sync_echo: str) -> EchoMode:
    """`sync_echo` on `interface` ("auto" resolved); raises ValueError (why, what to use) for a
    mode the interface cannot do."""
    mode = auto_echo(interface) if sync_echo == "auto" else sync_echo
    why = UNSUPPORTED.get((interface, mode))
    if why is not None:
        raise ValueError(f"sync_echo {mode} does not work with interface {interface}: {why}")
    if mode == "second_bus":
        return "second_bus"
    if mode == "own":
        return "own"
    raise ValueError(f"sync_echo {sync_echo!r}: auto, second_bus or own")
