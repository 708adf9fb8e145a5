"""The rig file's calibration records and uncertainty budgets, read for the commands: which
calibrations are past due (refused by `rig check` and `rig run`), which are due soon (`rig
devices` warns), what a session records (the calibrations in force, each channel's budget).

A calibration is in force up to and including its due date, expired from the day after. Today is
the system clock's date (`today()`; tests replace it). docs/hardware.md, docs/uncertainty.md.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.channels import CHANNEL_UNITS, GROUP
from drivers.uncertainty import (
    DEFAULT_PRODUCT,
    DEFAULT_STROKE_M,
    READING,
    SPAN,
    Budget,
    Component,
    product_components,
)

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from drivers.bench.rigfile_channels import Calibration

#: `rig devices` warns this many days before a calibration is due
WARN_DAYS = 30


def today() -> datetime.date:
    """The date calibrations are judged by: the system clock's (tests replace this function)."""
    return datetime.date.today()


@dataclass(frozen=True)
class Expired:
    channel: str
    due: datetime.date
    certificate: str | None

    def refusal(self) -> str:
        return (
            f"calibration of {self.channel} expired on {self.due.isoformat()} "
            f"(certificate {self.certificate or 'not given'}): recalibrate, or run with "
            f"--allow-expired-calibration"
        )


def expired(config: RigConfig, on: datetime.date | None = None) -> list[Expired]:
    """The channels whose calibration is past due on `on` (default today), in channel order."""
    d = on or today()
    return [
        Expired(ch, cal.due, cal.certificate)
        for ch, cal in _ordered(config.calibration)
        if cal.due is not None and d > cal.due
    ]


def due_rows(config: RigConfig, on: datetime.date | None = None) -> list[tuple[str, str, str]]:
    """(channel, the row's text, '' or a warning) per calibrated channel, for `rig devices`."""
    d = on or today()
    rows = []
    for ch, cal in _ordered(config.calibration):
        if cal.due is None:
            rows.append((ch, "no calibration record (scale and offset only, no due date)", ""))
            continue
        left = (cal.due - d).days
        cert = f"certificate {cal.certificate}" if cal.certificate else "no certificate id"
        since = f", calibrated {cal.date.isoformat()}" if cal.date else ""
        text = f"due {cal.due.isoformat()} ({cert}{since})"
        if left < 0:
            warn = f"calibration of {ch} expired on {cal.due.isoformat()} ({-left} days ago)"
        elif left <= WARN_DAYS:
            warn = f"calibration of {ch} is due on {cal.due.isoformat()}, in {left} days"
        else:
            warn = ""
        rows.append((ch, text, warn))
    return rows


def calibrations_in_force(
    config: RigConfig, on: datetime.date | None = None
) -> dict[str, dict[str, object]]:
    """Every calibration of the rig file as a session records it (dates as ISO text, U parsed,
    whether it was past due on the day)."""
    d = on or today()
    out: dict[str, dict[str, object]] = {}
    for ch, cal in _ordered(config.calibration):
        u = cal.expanded()
        out[ch] = {
            "scale": cal.scale,
            "offset": cal.offset,
            "units": cal.units,
            "certificate": cal.certificate,
            "date": cal.date.isoformat() if cal.date else None,
            "due": cal.due.isoformat() if cal.due else None,
            "U": None if u is None else u[0],
            "U_unit": None if u is None else u[1],
            "k": cal.k if u is not None else None,
            "expired": cal.due is not None and d > cal.due,
            "judged_on": d.isoformat(),
        }
    return out


def channel_budget(config: RigConfig, channel: str) -> Budget:
    """One channel's budget: its product's data-sheet components, the rig file's overrides, and
    its calibration's U in place of the calibrated terms where it has one."""
    over = config.uncertainty.get(channel)
    product = (over.product if over and over.product else None) or DEFAULT_PRODUCT[channel]
    comps = {c.name: c for c in product_components(product, GROUP[channel])}
    comps.update(_config_terms(config, channel))
    if over is not None:
        for name, t in over.components.items():
            if t is None:
                comps.pop(name, None)
            else:
                comps[name] = Component(
                    name, t.value, t.unit, t.distribution, t.source, t.assumed, t.k, t.calibrated
                )
    span = over.span if over is not None and over.span else _default_span(config, channel)
    b = Budget(channel, CHANNEL_UNITS[channel], product, span, tuple(comps.values()))
    cal = config.calibration.get(channel)
    u = cal.expanded() if cal is not None else None
    if cal is not None and u is not None:
        b = b.with_calibration(u[0], u[1], cal.k, cal.certificate or "")
    return b


def budgets(config: RigConfig) -> dict[str, Budget]:
    """Every channel's budget."""
    return {ch: channel_budget(config, ch) for ch in CHANNEL_UNITS}


def check_uncertainty(config: RigConfig) -> None:
    """The rig file's `uncertainty:` and calibration U against the channels: a ValueError that
    names the field and what is allowed."""
    for ch, over in config.uncertainty.items():
        allowed = (SPAN, READING, CHANNEL_UNITS[ch])
        for name, t in over.components.items():
            if t is not None and t.unit not in allowed:
                raise ValueError(
                    f"uncertainty.{ch}.components.{name}.unit is {t.unit!r}: one of "
                    + ", ".join(repr(a) for a in allowed)
                )
        try:
            b = channel_budget(config, ch)
        except ValueError as e:
            raise ValueError(f"uncertainty.{ch}: {e}") from None
        if b.span is None and any(c.unit == SPAN for c in b.components):
            raise ValueError(
                f"uncertainty.{ch}.span: a component in % of span needs the span ({ch} has no "
                f"default): give span in {CHANNEL_UNITS[ch]}"
            )
    for ch, cal in config.calibration.items():
        u = cal.expanded()
        if u is not None and u[1] not in (READING, CHANNEL_UNITS[ch]):
            raise ValueError(
                f"calibration.{ch}.U is {cal.U!r}: its unit must be % (of reading) or "
                f"{CHANNEL_UNITS[ch]}, the channel's"
            )


def _config_terms(config: RigConfig, channel: str) -> dict[str, Component]:
    """Components the rig file's own figures give: the CiA 401 module's resolution on the
    amplifier's monitor channels (half a count, through the monitor factor)."""
    cm = config.current_monitor
    if GROUP[channel] != "coil" or cm is None:
        return {}
    factor = cm.amps_per_volt if channel == "i_coil" else cm.volts_per_volt
    return {
        "resolution": Component(
            "resolution",
            cm.volts_per_count * factor / 2.0,
            CHANNEL_UNITS[channel],
            "rectangular",
            "half a count of current_monitor.volts_per_count through the monitor factor "
            "(the rig file)",
        )
    }


def _default_span(config: RigConfig, channel: str) -> float | None:
    """The span '% of span' refers to: a transmitter's range_mpa, the module's +-10 V through
    the monitor factor, the position's stroke [A]; None where no component needs one."""
    group = GROUP[channel]
    if group == "pressure":
        r = config.range_pa_of(channel)
        return (r[1] - r[0]) if r is not None else 10e6  # 0..100 bar [A] without range_mpa
    if group == "coil":
        cm = config.current_monitor
        factor = (
            1.0 if cm is None else (cm.amps_per_volt if channel == "i_coil" else cm.volts_per_volt)
        )
        return 20.0 * factor
    if group == "position":
        return DEFAULT_STROKE_M
    return None


def _ordered(cals: dict[str, Calibration]) -> list[tuple[str, Calibration]]:
    return [(ch, cals[ch]) for ch in CHANNEL_UNITS if ch in cals]


__all__ = [
    "WARN_DAYS",
    "today",
    "Expired",
    "expired",
    "due_rows",
    "calibrations_in_force",
    "channel_budget",
    "budgets",
    "check_uncertainty",
]
