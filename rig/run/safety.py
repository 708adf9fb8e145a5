"""Per-sample safety: which channels are checked against which limit, and the checks that find a
trip (over-pressure, over-current, a silent sensor, a generator read-back beyond the limits or
missing, a rig call's instrument fault, a rig whose data stopped coming).

Every sample of every block is checked as it arrives: any pressure channel above `max_pressure`
or reported out of its transmitter's range (rig.run.overrange: over range = over-pressure),
the coil current's magnitude above `max_coil_current_a`, a channel with no valid sample for the
rig's `sensor_timeout_s` (for the channels without a limit: no sample at all, valid or flagged),
`rig.check()` raising (it is called every 0.1 s of rig or wall time), any `InstrumentError` from
a rig call, a generator read-back above the limits (or missing). Each check returns the `Trip`
it found (or None); the runner puts the rig in its safe state first and raises it second
(`Monitor` does the checks of every poll).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING

import numpy as np

from drivers.core.blocks import Block
from drivers.core.errors import InstrumentError, SensorSilent
from drivers.bench.rigfile import RigConfig
from drivers.bench.riglike import AppliedDrive, RigEvent, RigLike
from model.units import MPA_TO_PA
from rig.run.acquisition import Acquisition, Channel
from rig.protocol.limits import LimitsInForce
from rig.run.overrange import earliest, range_trip
from rig.run.results import RigStalled, Trip

if TYPE_CHECKING:
    from rig.session import SessionWriter

__all__ = [
    "Monitor",
    "classify",
    "over_limit",
    "silent",
    "silence_s",
    "readback_trip",
    "rig_error_trip",
    "is_instrument_error",
    "invalid_data",
]


def is_instrument_error(e: BaseException) -> bool:
    return isinstance(e, InstrumentError)


def classify(c: Channel, limits: LimitsInForce) -> None:
    """Pressures (Pa, p_*) against max_pressure, the coil current's magnitude against
    max_coil_current; the others have no limit (only the silence check)."""
    if c.units == "Pa" and c.name.startswith("p_"):
        c.kind, c.limit = "pressure", limits.max_pressure_pa
    elif c.name.startswith("i_coil") or (c.units == "A" and c.name.startswith("i")):
        c.kind, c.limit, c.absolute = "current", limits.max_coil_current_a, True


def over_limit(
    blocks: Iterable[Block], channel: Callable[[str, str], Channel], limits: LimitsInForce
) -> Trip | None:
    """The earliest valid sample over its channel's limit in these blocks, as a Trip.
    channel(name, units): the channel's state (a channel not seen before is made on the spot,
    so that its first block is checked too)."""
    worst: tuple[float, Channel, float] | None = None
    for b in blocks:
        if not len(b.t_s):
            continue
        c = channel(b.channel, b.units)
        if not c.kind:
            continue
        v = b.value
        vv = np.abs(v) if c.absolute else v
        over = b.valid & np.isfinite(v) & (vv > c.limit)
        if over.any():
            k = int(np.argmax(over))
            if worst is None or b.t_s[k] < worst[0]:
                worst = (float(b.t_s[k]), c, float(v[k]))
    if worst is None:
        return None
    t, c, x = worst
    what = "over-pressure" if c.kind == "pressure" else "over-current"
    lim_name = "max_pressure" if c.kind == "pressure" else "max_coil_current"
    src = limits.source.get("max_pressure_pa" if c.kind == "pressure" else "max_coil_current_a", "")
    if c.kind == "pressure":
        msg = (
            f"{what}: {c.name} = {x / MPA_TO_PA:.4g} MPa > {lim_name} {c.limit / MPA_TO_PA:g} MPa "
            f"({src}) at t = {t:.4f} s"
        )
        return Trip(what, msg, channel=c.name, value=x, limit=c.limit, units="Pa", t_s=t)
    msg = f"{what}: {c.name} = {x:.4g} A (|i| > {lim_name} {c.limit:g} A, {src}) at t = {t:.4f} s"
    return Trip(what, msg, channel=c.name, value=x, limit=c.limit, units="A", t_s=t)


def silence_s(channel: str, limits: LimitsInForce, config: RigConfig) -> float:
    """How long a channel may be silent: the rig's sensor_timeout_s; for a polled instrument
    (the flow meter) at least one request timeout plus two poll periods, so that one missed
    reply does not trip (five in a row are the poller's fault)."""
    t = limits.sensor_timeout_s
    fm = config.flowmeter
    if channel in ("flow", "volume"):
        t = max(t, float(fm.timeout_s) + 2.0 / float(fm.poll_hz))
    return t


def silent(
    channels: Mapping[str, Channel],
    ref: float,
    t_start: float,
    limits: LimitsInForce,
    config: RigConfig,
) -> Trip | None:
    """A channel silent for longer than it may be at rig time `ref`, as a Trip."""
    for c in channels.values():
        # a channel the limits are checked on (pressures, coil current) must keep giving
        # *valid* samples: flagged ones cannot be checked; the others must keep giving samples
        # (a reading flagged invalid is a sample; a lost instrument shows in rig.check())
        last = c.last_valid_t if c.kind else max(c.last_t, t_start)
        quiet = ref - last
        timeout = silence_s(c.name, limits, config)
        if quiet > timeout:
            what = "no valid reading" if c.kind else "no reading"
            return Trip(
                "sensor silent",
                f"sensor silent: {c.name}: {what} for {quiet:.3f} s "
                f"(sensor_timeout_s {timeout:g} s) at t = {ref:.4f} s",
                channel=c.name,
                value=quiet,
                limit=timeout,
                units="s",
                t_s=ref,
            )
    return None


def invalid_data(
    names: Iterable[str], config: RigConfig, i: int, t0: float, t1: float
) -> tuple[Trip | None, list[str]]:
    """Channels with no valid sample in the whole measurement of step i: never a silent success.
    Per the rig file each trips (pressures, position, coil current by default: the first one is
    the Trip) or marks the step invalid_data (the flow meter by default; the session then ends
    completed_with_invalid_data). -> (the trip or None, the channels marked)."""
    marked = []
    for name in names:
        if config.when_invalid_of(name) == "trip":
            return Trip(
                "channel invalid",
                f"channel invalid: {name}: no valid sample in the "
                f"whole measurement of step {i + 1} ({t0:.3f} .. {t1:.3f} s)",
                channel=name,
                t_s=t1,
                step=i,
            ), []
        marked.append(name)
    return None, marked


def readback_trip(got: AppliedDrive, limits: LimitsInForce) -> Trip | None:
    """The generator's read-back, never the command in its place, against the limits: beyond
    them, or missing (not a finite number: a read-back that is not there is not a pass)."""
    t, g_vpp, g_f = float(got.t_s), float(got.vpp_v), float(got.frequency_hz)
    missing = [n for n, x in (("frequency", g_f), ("amplitude", g_vpp)) if not math.isfinite(x)]
    if missing:
        return Trip(
            "generator",
            f"generator read-back missing ({' and '.join(missing)}: "
            f"{g_f:g} Hz, {g_vpp:g} Vpp): the drive cannot be checked against the "
            f"limits at t = {t:.4f} s",
            channel="generator",
            value=g_vpp,
            limit=limits.max_vpp_v,
            units="V",
            t_s=t,
        )
    if g_vpp > limits.max_vpp_v * (1 + 1e-9) + 1e-9 or g_f > limits.max_frequency_hz * (1 + 1e-9):
        return Trip(
            "generator",
            f"generator read back {g_f:g} Hz, {g_vpp:g} Vpp: beyond the "
            f"limits in force (max_vpp_v {limits.max_vpp_v:g} V, max_frequency_hz "
            f"{limits.max_frequency_hz:g} Hz) at t = {t:.4f} s",
            channel="generator",
            value=g_vpp,
            limit=limits.max_vpp_v,
            units="V",
            t_s=t,
        )
    return None


def rig_error_trip(
    e: BaseException, t_s: float, what: str = "", from_check: bool = False
) -> Trip | None:
    """An instrument error from a rig call as a Trip (None: not an instrument error). From
    rig.check(): a silent CAN node (SensorSilent) is a 'sensor silent' trip naming its channel."""
    if not is_instrument_error(e):
        return None
    trip = _rig_error_trip(e, t_s, what, from_check)
    trip.faults = tuple(getattr(e, "faults", ()))  # (an interlock trip: rig.run.interlock)
    return trip


def _rig_error_trip(e: BaseException, t_s: float, what: str, from_check: bool) -> Trip:
    if from_check:
        if isinstance(e, SensorSilent):
            return Trip("sensor silent", f"sensor silent: {e}", channel=e.channel, t_s=t_s)
        return Trip("instrument fault", f"instrument fault: {e}", t_s=t_s)
    where = f" ({what})" if what else ""
    return Trip("instrument fault", f"instrument fault{where}: {e}", t_s=t_s)


class Monitor:
    """Every poll's checks: the rig's blocks read (an instrument fault trips), each sample
    against its limit before it is buffered, a rig that stopped delivering (RigStalled), a
    silent channel, and rig.check() every check_interval_s of rig or wall time.
    trip_now(trip) -> trip: the runner's (safe state first); every Trip raised has been
    through it."""

    def __init__(
        self,
        rig: RigLike,
        acq: Acquisition,
        limits: LimitsInForce,
        trip_now: Callable[[Trip], Trip],
        *,
        check_interval_s: float = 0.1,
        stall_timeout_s: float = 10.0,
    ) -> None:
        self.rig, self.acq, self.limits, self.trip_now = rig, acq, limits, trip_now
        self.check_interval_s = check_interval_s
        self.stall_timeout_s = stall_timeout_s
        self.virtual = bool(rig.clock.virtual)
        self.last_check = -math.inf  # wall time of the last rig.check()
        self.last_check_rig = -math.inf  # and its rig time: whichever is 0.1 s old first
        self.last_data_wall = time.monotonic()
        self.on_event: Callable[[RigEvent], None] | None = None  # each rig event, too
        # x_L against the cylinder's travel (rig.run.stroke.StrokeKeeper.check_blocks)
        self.stroke: Callable[[list[Block], int | None], Trip | None] | None = None

    def now(self) -> float:
        return float(self.rig.clock.now())

    def read(self, session: SessionWriter, step: int | None) -> list[Block]:
        """The rig's events to the session, then every block that arrived, checked sample by
        sample and buffered (an over-limit sample: the safe state at once, then buffered)."""
        for ev in self.rig.take_events():  # e.g. a CAN node's EMCY, as read
            session.event(ev.kind, ev.message, t_s=ev.t_s, step=step)
            if self.on_event is not None:  # (the suspenders: rig.run.suspend)
                self.on_event(ev)
        try:
            blocks = self.rig.read_blocks()
        except Exception as e:
            trip = rig_error_trip(e, self.now())
            if trip is not None:
                raise self.trip_now(trip) from e
            raise
        trip = earliest(
            over_limit(blocks, self.acq.channel, self.limits),
            range_trip(blocks, self.acq.channel, self.limits, self.rig.config),
            self.stroke(blocks, step) if self.stroke is not None else None,  # x_L near an end
        )
        if trip is not None:
            self.trip_now(trip)  # safe state AT ONCE, before anything is written
            self.acq.ingest(blocks)
            raise trip
        self.acq.ingest(blocks)
        return blocks

    def watch(self, n_new: int) -> None:
        """After a read of n_new samples: the stall watchdog, the silence check, rig.check()."""
        wall = time.monotonic()
        if n_new:
            self.last_data_wall = wall
        elif wall - self.last_data_wall > self.stall_timeout_s:
            raise RigStalled(
                f"the rig delivered no data for {self.stall_timeout_s:g} s (wall "
                f"time); rig clock at {self.now():.3f} s"
            )
        self.check_silence()
        self.check_rig(wall)

    def check_silence(self) -> None:
        # reference: rig time now (real time); in virtual time the data's own frontier, as the
        # virtual clock may run ahead of what the runner has read (stalls: the wall watchdog)
        if self.virtual:
            ref = self.acq.newest()
            if not math.isfinite(ref):
                return
        else:
            ref = self.now()
        trip = silent(self.acq.channels, ref, self.acq.t_start, self.limits, self.rig.config)
        if trip is not None:
            raise self.trip_now(trip)

    def check_rig(self, wall: float) -> None:
        """rig.check() every check_interval_s of rig or wall time, whichever comes first."""
        t_rig = self.now()
        if (
            wall - self.last_check < self.check_interval_s
            and t_rig - self.last_check_rig < self.check_interval_s
        ):
            return
        self.last_check, self.last_check_rig = wall, t_rig
        self._check()

    def verify(self) -> None:
        """rig.check() now, the amplifier's faults read first (rig.check's `fresh`): the end of
        a window that is a verdict on the sensors only if the drive stayed on (the probe)."""
        self.last_check, self.last_check_rig = time.monotonic(), self.now()
        self._check(fresh=True)

    def _check(self, fresh: bool = False) -> None:
        try:
            self.rig.check(fresh=fresh)
        except Exception as e:
            trip = rig_error_trip(e, self.now(), from_check=True)
            if trip is not None:
                raise self.trip_now(trip) from e
            raise
