"""The HUBERT A1230's serial protocol as its manual gives it (INSTRUMENTS.md §2): the line
settings, the command table with ranges, the status and error bits, a request frame."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

BAUDRATE = 9600


DEFAULT_ADDRESS = 1


BROADCAST_ADDRESS = 100  # answered by every amplifier [C]


FRAME_TIMER_S = 0.5  # the amplifier drops a frame not complete after this [C]


DEFAULT_TIMEOUT_S = 0.6  # > FRAME_TIMER_S, so that a 0xFD arrives within one read


REPLY_FRAME_TIMEOUT = 0xFD  # "frame not complete within 500 ms" [C]


REPLY_UNKNOWN = 0xFE  # "unknown command" [C]


AMPLIFIER_TYPE = 0x10  # the answer of 0x14 for an A1230 [C]


MAX_FOREIGN_FRAMES = 8  # foreign-address frames skipped while waiting for ours


@dataclass(frozen=True)
class Command:
    """One entry of the command table: request data bytes, reply data bytes, meaning."""

    code: int
    data_len: int
    reply_len: int
    meaning: str

    @property
    def request_length(self) -> int:
        return 3 + self.data_len

    @property
    def reply_length(self) -> int:
        return 3 + self.reply_len


COMMANDS: dict[str, Command] = {
    "status": Command(0x01, 0, 1, "status byte (STATUS_BITS)"),
    "input_50": Command(0x02, 1, 0, "50 Ω input relay: 0 off, 1 on"),
    "input_100k": Command(0x03, 1, 0, "100 kΩ input relay: 0 off, 1 on"),
    "output": Command(0x04, 1, 0, "output relay (start/stop): 0 off, 1 on"),
    "operating_voltage": Command(
        0x05, 1, 0, "operating voltage: 0 low, 1 high, 2 only UB+ (rest not documented)"
    ),
    "temperature": Command(0x06, 0, 1, "heat-sink temperature, 1 byte °C [A]"),
    "power_loss": Command(0x08, 0, 1, "average power loss, % of the threshold"),
    "errors": Command(0x09, 0, 1, "error byte (ERROR_BITS)"),
    "set_start_config": Command(
        0x10, 1, 0, "start configuration: b0 50 Ω, b1 100 kΩ, b2 +supply high, b3 −supply high"
    ),
    "start_config": Command(0x11, 0, 1, "start configuration query (default 0x0C)"),
    "set_address": Command(0x12, 1, 0, "device address 1..99"),
    "address": Command(0x13, 0, 1, "device address query"),
    "type": Command(0x14, 0, 1, "amplifier type (0x10)"),
    "firmware": Command(0x15, 0, 1, "firmware revision"),
    "hardware": Command(0x17, 0, 1, "hardware revision query (0x21 = 2.1); 0x16 is never sent"),
    "set_interlock_mode": Command(0x53, 1, 0, "interlock mode: 0 latching, 1 live"),
    "interlock_reset": Command(0x54, 1, 0, "interlock reset: 0 resets a latched trip"),
    "interlock_mode": Command(0x55, 0, 1, "interlock mode query: 0 latching, 1 live, 2 off"),
    "interlock_signal": Command(0x56, 0, 1, "interlock signal: 0 off, 1 on (open)"),
}


BY_CODE: dict[int, Command] = {c.code: c for c in COMMANDS.values()}


STATUS_BITS = {
    0: "ready",
    1: "overload_shutdown",
    2: "over_temperature",
    3: "output_relay",
    4: "input_50_relay",
    5: "input_100k_relay",
    6: "supply_pos_high",
    7: "supply_neg_high",
}


ERROR_BITS = {
    0: "short_circuit",
    1: "overcurrent_pos",
    2: "overcurrent_neg",
    3: "power_loss_pos",
    4: "power_loss_neg",
    5: "heatsink_overtemp",
    6: "transformer_overtemp",
    7: "hardware_failure",
}


INTERLOCK_MODES = {0: "latching", 1: "live", 2: "off"}


#: what 0x56 = 1 ("on") means: the loop open (output blocked) or closed (output allowed)
InterlockOnMeans = Literal["loop_open", "loop_closed"]


INTERLOCK_ON_MEANS: InterlockOnMeans = "loop_open"  # [A]: not in the manual; verify on the bench


def error_names(error_byte: int) -> tuple[str, ...]:
    """Names of the bits set in an 0x09 error byte."""
    return tuple(n for b, n in ERROR_BITS.items() if error_byte >> b & 1)


def status_fault_names(status: int) -> tuple[str, ...]:
    """Fault names carried by a status byte (b1 overload shutdown/power loss, b2 overtemp)."""
    return tuple(STATUS_BITS[b] for b in (1, 2) if status >> b & 1)


def encode_request(address: int, command: Command, data: bytes = b"") -> bytes:
    """``[length][address][command][data]`` with the length counting the whole frame."""
    if len(data) != command.data_len:
        raise ValueError(f"command 0x{command.code:02X} takes {command.data_len} data byte(s)")
    return bytes((command.request_length, address, command.code)) + data


def _revision(byte: int) -> str:
    """0x21 -> "2.1" (the manual's hardware revision format; used for the firmware too [A])."""
    return f"{byte >> 4}.{byte & 0x0F}"
