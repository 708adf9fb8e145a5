"""`FakeRig`: the rig's interface (drivers.bench.riglike.RigLike) over synthetic signals, shipped
beside the real `Rig` so every test of the runner and the CLI drives the same fake (and a type
checker holds both to the Protocol: tests/drivers/bench/riglike_conformance.py).

No instruments, no threads: a virtual clock that moves `dt_read` seconds per `read_blocks` call,
1 kHz CAN channels and a 15 Hz flow meter computed in closed form, and fault hooks (spikes,
silent or flagged channels, faults raised by `check`, failing safe states and closes).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from drivers.bench.rigfile import CHECK_NAMES, CheckOptions, load_rig
from drivers.bench.riglike import (
    AcquisitionStats,
    AppliedDrive,
    RigEvent,
    SafeAttempt,
    SafeStateReport,
)
from drivers.core.blocks import Block
from drivers.core.clock import RigClock, VirtualClock
from drivers.core.errors import InstrumentFault

A_L = 1.9e-4  # the fake's "model" piston area (passed to the runner as area_m2)
CAN_CHANNELS = ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L")
CHANNELS = {
    "p_ch": "Pa",
    "p_h": "Pa",
    "p_l": "Pa",
    "p_acc": "Pa",
    "x_L": "m",
    "v_L": "m/s",
    "i_coil": "A",
    "u_coil": "V",
    "flow": "m^3/s",
    "volume": "m^3",
}


class FakeRig:
    """The Rig's interface over synthetic signals. 1 kHz channels, a 15 Hz flow meter.

    With the drive on (generator output on and amplifier enabled) at f, Vpp, bias: the piston
    moves at V_PER_VPP * Vpp m/s with a ripple of RIPPLE m at f; p_h = accumulator + 1e5 * Vpp
    + 2e4 sin; i_coil = 0.7 * Vpp sin. Every sample handed out is remembered in `produced`.
    """

    V_PER_VPP = 0.02
    RIPPLE = 5e-5

    def __init__(
        self, *, simulated: bool = True, dt_read: float = 0.01, rig_file: str | Path | None = None
    ) -> None:
        self.config, self.rig_text, self.rig_path = load_rig(rig_file)
        if not self.config.checks:  # its signals are no plant's: the model's checks are off
            off = CheckOptions(commissioning="off", each_step="off")
            checks = {name: off for name in CHECK_NAMES}
            self.config = self.config.model_copy(update={"checks": checks})
        self.clock: RigClock = VirtualClock()  # (RigLike's type: a type checker checks it)
        self.simulated = simulated
        self.channels = dict(CHANNELS)
        self.dt_read = dt_read
        self.calls: list[tuple[object, ...]] = []  # (name, rig time, arguments ...)
        self.gen = {"f": 1000.0, "vpp": 0.1, "off": 0.0, "on": False}
        self.amp_on = False
        self.acc_pa, self.load_kg = 3e5, 0.0
        self.x = 0.0
        self.vol_base = 0.0  # volume pumped before the last re-centre [m^3]
        self.started = False
        self.closed = False
        self._t = 0.0
        self._k = 0  # 1 kHz sample counter
        self._kf = 0  # 15 Hz flow sample counter
        self.produced: dict[str, list[np.ndarray]] = {c: [] for c in CHANNELS}
        # fault injection
        self.spike: tuple[float, str, float] | None = None  # (from t, channel, added value)
        self.silent: tuple[float, str] | None = None  # (from t, channel): no samples
        self.invalid: tuple[float, str] | None = None  # (from t, channel): flagged
        self.check_fault_at: float | None = None
        self.interlock_at: float | None = None  # check() raises the amplifier's interlock_open
        self.raise_at: tuple[float, BaseException] | None = None
        self.safe_state_errors: list[str] = []
        self.close_raises = False
        self.on_read: Callable[[float], None] | None = None  # callback(t) per read
        # the CAN channels delivered this late (a SYNC master running behind: each sample is
        # still stamped with its own time, it only reaches the runner later)
        self.can_lag_s = 0.0
        self._held: dict[str, list[Block]] = {}

    # -- the Rig API
    def identities(self) -> dict[str, str]:
        return {"generator": "FAKE,GEN", "amplifier": "FAKE AMP", "flowmeter": "FAKE FLOW"}

    def quanta(self) -> dict[str, tuple[float, float]]:
        return {}  # its values are floats of its own, no sensor's counts

    def start(self) -> None:
        self.calls.append(("start", self.clock.now()))
        self.started = True

    def _driving(self) -> bool:
        return bool(self.gen["on"]) and self.amp_on

    def read_blocks(self) -> list[Block]:
        # time moves dt_read a read, as far as the clock's holders let it (the runner holds rig
        # time still while it works, as the simulated rig's clock does: the reads come from the
        # holder's own thread here, so they never wait for it)
        if not isinstance(self.clock, VirtualClock):
            raise TypeError(f"the fake rig reads on a virtual clock, not {self.clock!r}")
        self.clock.advance_to(self._t + self.dt_read, wait=False)
        t0, t1 = self._t, max(self._t, self.clock.now())
        self._t = t1
        if self.on_read is not None:
            self.on_read(t1)
        if self.raise_at and t1 >= self.raise_at[0]:
            raise self.raise_at[1]
        if not self.started:
            return []
        k1 = int(math.ceil(t1 * 1000 - 1e-9))  # every sample taken before t1
        t = np.arange(self._k, k1) / 1000.0
        self._k = k1
        kf1 = int(math.ceil(t1 * 15 - 1e-9))
        tf = np.arange(self._kf, kf1) / 15.0
        self._kf = kf1
        f, vpp, off = self.gen["f"], self.gen["vpp"], self.gen["off"]
        drive = self._driving()
        v = self.V_PER_VPP * vpp if drive else 0.0
        ph = 2 * np.pi * f * t
        s = np.sin(ph) if drive else np.zeros_like(t)
        # x grows at v (exactly, sample by sample) plus a ripple at f
        x = self.x + v * (t - t0) + self.RIPPLE * s
        self.x += v * (t1 - t0)
        vals = {
            "p_ch": self.acc_pa + 1.2e5 * vpp * drive + 3e4 * s,
            "p_h": self.acc_pa + 1e5 * vpp * drive + 2e4 * s,
            "p_l": self.acc_pa - 1e4 * s,
            "p_acc": np.full_like(t, self.acc_pa),
            "x_L": x,
            "v_L": v + 0 * t,
            "i_coil": 0.7 * vpp * s * drive,
            "u_coil": (off + vpp / 2 * s) * drive,
        }
        out: list[Block] = []
        for ch, val in vals.items():
            out.append(self._block(ch, t, np.asarray(val, float) + 0 * t))
        out.append(self._block("flow", tf, np.full(tf.shape, A_L * v)))
        out.append(self._block("volume", tf, np.full(tf.shape, self.vol_base + A_L * self.x)))
        if self.can_lag_s > 0:
            out = [
                self._hold(b, t1 - self.can_lag_s) if b.channel in CAN_CHANNELS else b for b in out
            ]
        return [b for b in out if len(b)]

    def _hold(self, b: Block, until: float) -> Block:
        """Keep back the part of a CAN block stamped at or after `until`; hand out the rest."""
        held = self._held.setdefault(b.channel, []) + [b]
        t = np.concatenate([x.t_s for x in held])
        v = np.concatenate([x.value for x in held])
        ok = np.concatenate([x.valid for x in held])
        k = int(np.searchsorted(t, until))
        self._held[b.channel] = [Block(b.channel, t[k:], v[k:], ok[k:], b.units)]
        return Block(b.channel, t[:k], v[:k], ok[:k], b.units)

    def _block(self, ch: str, t: np.ndarray, v: np.ndarray) -> Block:
        v = v.copy()
        ok = np.ones(t.shape, bool)
        if self.spike and ch == self.spike[1]:
            v[t >= self.spike[0]] += self.spike[2]
        if self.silent and ch == self.silent[1]:
            keep = t < self.silent[0]
            t, v, ok = t[keep], v[keep], ok[keep]
        if self.invalid and ch == self.invalid[1]:
            bad = t >= self.invalid[0]
            v[bad] = np.nan
            ok[bad] = False
        if t.size:
            self.produced[ch].append(t.copy())
        return Block(ch, t, v, ok, CHANNELS[ch])

    def apply_drive(self, frequency_hz: float, vpp_v: float, offset_v: float) -> AppliedDrive:
        t = self.clock.now()
        self.calls.append(("apply_drive", t, frequency_hz, vpp_v, offset_v))
        self.gen.update(f=frequency_hz, vpp=vpp_v, off=offset_v)
        return AppliedDrive(
            frequency_hz=frequency_hz,
            vpp_v=vpp_v,
            offset_v=offset_v,
            output_on=bool(self.gen["on"]),
            t_s=t,
            gain=1.0,
        )

    def drive_on(self) -> None:
        self.calls.append(("drive_on", self.clock.now()))
        self.amp_on = True
        self.gen["on"] = True

    def drive_off(self) -> None:
        self.calls.append(("drive_off", self.clock.now()))
        self.gen["on"] = False
        self.amp_on = False

    def set_load(self, kg: float) -> None:
        if not self.simulated:
            raise NotImplementedError("changing the load is done by the operator")
        self.calls.append(("set_load", self.clock.now(), kg))
        self.load_kg = kg

    def set_accumulator(self, pa: float) -> None:
        if not self.simulated:
            raise NotImplementedError("recharging the accumulator is done by the operator")
        self.calls.append(("set_accumulator", self.clock.now(), pa))
        self.acc_pa = pa

    def recentre(self) -> None:
        """The piston back to x_L = 0, as the simulated plant does (the volume keeps counting)."""
        self.calls.append(("recentre", self.clock.now()))
        self.vol_base += A_L * self.x
        self.x = 0.0

    def reset_interlock(self) -> bool:
        self.calls.append(("reset_interlock", self.clock.now()))
        self.interlock_at = None
        return True

    def acquisition_stats(self) -> AcquisitionStats:
        return AcquisitionStats(
            can_sync_sent=self._k,
            can_sync_skipped=0,
            can_sync_slots=self._k,
            can_sync_on_time=self._k,
            can_sync_late_ms_hist={"<0.1": self._k},  # every SYNC on time
            can_sync_producer_sent=self._k,
            can_reply_timeouts=0,
            can_late_max_s=0.0,
            can_sync_timer="thread",
            can_timebase="host",
            can_missing=0,
            can_bad_frames=0,
            can_invalid=0,
            can_emcy=0,
            can_bus_load=0.0,
            flow_polls=0,
            flow_errors=0,
        )

    def take_events(self) -> list[RigEvent]:
        return []

    def check(self, *, fresh: bool = False) -> None:
        if self.interlock_at is not None and self.clock.now() >= self.interlock_at:
            raise InstrumentFault(
                "amplifier", "check_faults", "amplifier fault: interlock_open", ("interlock_open",)
            )
        if self.check_fault_at is not None and self.clock.now() >= self.check_fault_at:
            raise InstrumentFault(
                "amplifier",
                "monitor stream",
                "fault byte 0x04: over_temperature",
                ("over_temperature",),
            )

    def safe_state(self) -> SafeStateReport:
        self.calls.append(("safe_state", self.clock.now()))
        self.gen["on"] = False
        self.amp_on = False
        failed = " ".join(self.safe_state_errors)
        log = tuple(
            SafeAttempt(part, 1, 0.0, 0.0, failed if part in failed else "")
            for part in ("generator", "amplifier")
        )
        return SafeStateReport(
            errors=tuple(self.safe_state_errors),
            generator_off_s=None if "generator" in failed else 0.0,
            standby_s=None if "amplifier" in failed else 0.0,
            log=log,
        )

    def close(self) -> None:
        self.calls.append(("close", self.clock.now()))
        self.closed = True
        if self.close_raises:
            raise RuntimeError("transport would not close")

    # helpers for the tests
    def names(self) -> list[object]:
        return [c[0] for c in self.calls]

    def first(self, name: str) -> tuple[object, ...]:
        return next(c for c in self.calls if c[0] == name)
