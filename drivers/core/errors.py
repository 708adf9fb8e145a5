"""Typed errors raised by every instrument driver.

Each error names the instrument, the command that was being executed and what came back
(or did not), so a log line alone says what went wrong. Drivers never return a silently wrong
value: a timeout, a malformed reply, a bad checksum or an error reported by the instrument
raises one of these.
"""

from __future__ import annotations


class InstrumentError(Exception):
    """Base class: something went wrong talking to (or inside) an instrument.

    `identified`: raised while a rig connected, what it had opened and identified before (the
    session of a failed connect records it)."""

    identified: tuple[str, ...] = ()

    def __init__(
        self, instrument: str, command: str, detail: str, reply: bytes | str | None = None
    ) -> None:
        self.instrument = instrument
        self.command = command
        self.detail = detail
        self.reply = reply
        text = f"{instrument}: {command}: {detail}"
        if reply is not None:
            text += f" (reply {reply!r})"
        super().__init__(text)


class InstrumentTimeout(InstrumentError):
    """No (complete) reply within the read timeout."""


class ProtocolError(InstrumentError):
    """A reply that does not parse: wrong framing, wrong length, unexpected content."""


class ChecksumError(ProtocolError):
    """A frame whose checksum does not match its content."""


class InstrumentFault(InstrumentError):
    """The instrument reports a fault condition (e.g. amplifier over-temperature)."""

    def __init__(
        self,
        instrument: str,
        command: str,
        detail: str,
        faults: tuple[str, ...] = (),
        reply: bytes | str | None = None,
    ) -> None:
        self.faults = faults
        super().__init__(instrument, command, detail, reply)


class SCPIError(InstrumentError):
    """An entry from an SCPI instrument's error queue (`SYST:ERR?`)."""

    def __init__(self, instrument: str, command: str, code: int, message: str) -> None:
        self.code = code
        self.message = message
        super().__init__(instrument, command, f'SCPI error {code:+d},"{message}"')


class ModbusError(InstrumentError):
    """A Modbus exception response (the device answered, refusing the request)."""

    def __init__(self, instrument: str, command: str, exception_code: int, meaning: str) -> None:
        self.exception_code = exception_code
        super().__init__(instrument, command, f"Modbus exception {exception_code} ({meaning})")


class SensorSilent(InstrumentTimeout):
    """A CAN node that is not heard: heartbeat lost (consumer time exceeded), never heard at
    connect, or no process data while SYNCs go out. Names the node id and its channel."""

    def __init__(self, node_id: int, channel: str, detail: str, command: str = "heartbeat") -> None:
        self.node_id = node_id
        self.channel = channel
        super().__init__(f"CAN node 0x{node_id:02X} ({channel})", command, detail)
