"""The rig file's CAN section: interface, bitrate, SYNC and its timer, echo, time base,
heartbeats."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from drivers.canopen.echo import EchoMode, resolve_echo

if TYPE_CHECKING:
    pass
from drivers.bench.rigfile_base import _Strict


class CanBus(_Strict):
    """The CAN bus and the rig's SYNC (drivers/canopen/master.py). On the simulated rig the bus is the
    simulated bench's (interface, channel, host and port are filled in by it)."""

    interface: str = Field(
        "socketcan",
        description="python-can interface: socketcan, pcan, kvaser, "
        "socketcand, ... (any python-can interface name)",
    )
    channel: str | int = Field(
        "can0", description="the interface's channel: can0, PCAN_USBBUS1, 0 (kvaser)"
    )
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000)
    host: str | None = Field(None, description="socketcand server host")
    port: int | None = Field(
        None, ge=1, le=65535, description="socketcand server port (29536 by default)"
    )
    socketcand_client: Literal["bulk", "python-can"] = Field(
        "bulk",
        description="socketcand only: bulk = the rig's client (python-can's Bus API, the stream "
        "parsed in bulk: drivers/canopen/master_socketcand.py); python-can = python-can's own "
        "client (its `options` apply)",
    )
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="further python-can keyword arguments, passed as they are"
    )
    sync_hz: float = Field(
        1000.0, gt=0, le=10_000, description="SYNC rate = sample rate of CAN sensors"
    )
    sync_counter: int = Field(
        0,
        ge=0,
        le=240,
        description="CiA 301 0x1019: 0 = SYNC without counter "
        "(DLC 0), 2..240 = counter overflow, written to every node",
    )
    sync_window_us: int = Field(
        0,
        ge=0,
        le=1_000_000,
        description="0x1007 synchronous window written to every node (0: leave the node's)",
    )
    sync_timer: Literal["auto", "thread", "periodic", "bcm"] = Field(
        "auto",
        description="periodic: python-can send_periodic (kernel-timed on socketcan); bcm: a "
        "cyclic job of the socketcand server's broadcast manager; thread: the rig's own timing "
        "thread; auto: periodic on socketcan, bcm on socketcand, thread elsewhere",
    )
    sync_echo: Literal["auto", "second_bus", "own"] = Field(
        "auto",
        description="how the master sees its SYNC in bus order: sent on a second bus "
        "on the same channel, or on one bus opened with receive_own_messages; auto: the one "
        "the interface supports (drivers/canopen/echo.py: own on pcan and kvaser, second_bus "
        "on socketcan, socketcand and virtual)",
    )
    timebase: Literal["auto", "host", "estimate"] = Field(
        "auto",
        description="receive timestamps on the host clock (socketcan, socketcand, pcan with "
        "the uptime package) or an offset to estimate (pcan without uptime, kvaser); auto: by interface",
    )
    heartbeat_ms: int = Field(
        100, ge=10, le=10_000, description="producer heartbeat time written to every node"
    )
    heartbeat_timeout_s: float = Field(2.0, gt=0, le=60)
    heartbeat_consumer_ms: int | None = Field(
        None,
        le=65_535,
        description="heartbeat consumer time: a node whose last heartbeat is older trips "
        "(heartbeat lost), as a node silent on its TPDOs that long does; more than heartbeat_ms, "
        "at most 65535 (CiA 301 0x1016's 16 bits); default (none): 3 x heartbeat_ms",
    )

    def consumer_time_s(self) -> float:
        """The heartbeat consumer time (s): the rig file's, or 3 x the producer time."""
        ms = (
            3 * self.heartbeat_ms
            if self.heartbeat_consumer_ms is None
            else self.heartbeat_consumer_ms
        )
        return ms / 1000.0

    @field_validator("sync_echo")
    @classmethod
    def _echo(cls, v: str, info: ValidationInfo) -> str:
        resolve_echo(str(info.data.get("interface", "")), v)  # refuses what the interface cannot
        return v

    def resolved_echo(self) -> EchoMode:
        """sync_echo with auto resolved for this interface (drivers/canopen/echo.py)."""
        return resolve_echo(self.interface, self.sync_echo)

    @model_validator(mode="after")
    def _check(self):
        if self.sync_counter == 1:
            raise ValueError("sync_counter 1 is invalid in CiA 301 (0 = no counter, 2..240)")
        hc = self.heartbeat_consumer_ms
        if hc is not None and hc <= self.heartbeat_ms:
            raise ValueError(
                f"heartbeat_consumer_ms {hc}: must be more than heartbeat_ms "
                f"({self.heartbeat_ms}) and at most 65535 (ms)"
            )
        if self.interface == "socketcand" and (self.host is None):
            raise ValueError("interface socketcand needs host (and port, default 29536)")
        return self

    def python_can_kwargs(self) -> dict[str, str | int | float | bool]:
        """What python-can's `can.Bus(...)` takes for this bus (bitrate only where it applies)."""
        kw: dict[str, str | int | float | bool] = {
            "interface": self.interface,
            "channel": self.channel,
        }
        if self.interface not in ("socketcand", "virtual", "socketcan"):
            kw["bitrate"] = self.bitrate
        if self.interface == "socketcand":
            kw["host"] = str(self.host)
            kw["port"] = int(self.port or 29536)
        kw.update(self.options)
        return kw

    def resolved_timebase(self) -> str:
        if self.timebase != "auto":
            return self.timebase
        if self.interface in ("socketcan", "socketcand", "virtual"):
            return "host"
        if self.interface == "pcan":
            try:
                import uptime  # noqa: F401 - python-can makes pcan stamps epoch-based with it

                return "host"
            except ImportError:
                return "estimate"
        return "estimate"

    def resolved_timer(self) -> str:
        if self.sync_timer != "auto":
            return self.sync_timer
        if self.sync_counter:
            return "thread"  # the counter changes every frame: ours to send
        return {"socketcan": "periodic", "socketcand": "bcm"}.get(self.interface, "thread")
