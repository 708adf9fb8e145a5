"""Where the rerun stream puts each series and in what units: the entity paths
(/<kind>/<group>/<channel>), the display units of every SI unit, and the viewer's layout (the
blueprint sent at start). docs/rerun.md shows the tree. No rerun call here but the blueprint's.
"""

from __future__ import annotations

from drivers.channels import CHANNEL_UNITS, GROUP

from typing import TYPE_CHECKING, Mapping, overload

from rig.live.stream_sink import kind_of

if TYPE_CHECKING:
    import numpy as np
    import rerun.blueprint as rrb

#: m^3/s -> L/min: model.units.M3S_TO_LPM, not imported (`model` loads numba, +63 MB in the
#: stream's child process); tests/rig/live/test_stream.py checks the two are equal
M3S_TO_LPM = 60_000.0

#: the timeline of every series: rig-clock time as a duration (integer nanoseconds)
RIG_TIME = "rig_time"
#: the timeline of step boundaries, setpoints and the sweep curve: the step index
STEP_TIMELINE = "step"

# SI units of a channel -> (quantity group, display units, multiplier, divisor): the value shown
# is SI value * multiplier / divisor (a divisor where it keeps decimal values exact: 4e5 Pa / 1e6
# is 0.4 MPa, while 4e5 * 1e-6 is 0.39999999999999997)
_UNITS: dict[str, tuple[str, str, float, float]] = {
    "Pa": ("pressure", "MPa", 1.0, 1e6),
    "m": ("position", "mm", 1e3, 1.0),
    "m/s": ("velocity", "mm/s", 1e3, 1.0),
    "A": ("coil", "A", 1.0, 1.0),
    "V": ("coil", "V", 1.0, 1.0),
    "m^3/s": ("flow", "L/min", M3S_TO_LPM, 1.0),
    "m^3": ("volume", "mL", 1e6, 1.0),
    "K": ("temperature", "K", 1.0, 1.0),
}
# the rig's own channel names (drivers/bench/rig.py) and their groups, whatever units they come in
_NAME_GROUP = {**GROUP, "q": "flow"}  # (drivers/channels.py; "q": a flow by its symbol)
#: the channels of the built-in rig (drivers/bench/rig.py), used for the blueprint when none are given
RIG_CHANNELS = dict(CHANNEL_UNITS)
_GROUP_ORDER = (
    "pressure",
    "flow",
    "position",
    "velocity",
    "coil",
    "volume",
    "temperature",
    "other",
)
#: setpoint names -> (display name, SI units): the accumulator is shown in MPa like the pressures
SETPOINT_DISPLAY = {"accumulator_pa": ("accumulator_mpa", "Pa")}
#: keys of Step.as_dict() that are not setpoints: not plotted
NOT_SETPOINTS = {"index", "sweep", "repeat", "label", "prompts", "ramp_s", "settle_s", "measure_s"}
KIND_COLOR = {"measured": (31, 119, 180), "model": (255, 127, 14), "residual": (44, 160, 44)}


def group_of(channel: str, units: str = "") -> str:
    """The quantity group of a channel: pressure, position, velocity, coil, flow, volume, ..."""
    if channel in _NAME_GROUP:
        return _NAME_GROUP[channel]
    return _UNITS[units][0] if units in _UNITS else "other"


def display_units(units: str) -> tuple[str, float]:
    """(display units, factor): the value shown is about SI value x factor (Pa -> MPa, m^3/s ->
    L/min, m -> mm, m/s -> mm/s, m^3 -> mL; A, V, K and unknown units unchanged). The exact
    conversion is `to_display`."""
    u = _UNITS.get(units)
    return (u[1], u[2] / u[3]) if u else (units, 1.0)


@overload
def to_display(units: str, value: float) -> float: ...
@overload
def to_display(units: str, value: np.ndarray) -> np.ndarray: ...
def to_display(units: str, value: float | np.ndarray) -> float | np.ndarray:
    """SI values (float or array) in the display units of `units` (see display_units)."""
    u = _UNITS.get(units)
    if u is None:
        return value
    v = value * u[2] if u[2] != 1.0 else value
    return v / u[3] if u[3] != 1.0 else v


def entity_path(kind: str, channel: str, units: str = "") -> str:
    """/<kind>/<group>/<channel>, e.g. /measured/pressure/p_h; kind "channels" means measured."""
    return f"/{kind_of(kind)}/{group_of(channel, units)}/{channel}"


def _series_views(
    channels: Mapping[str, str],
) -> tuple[list[rrb.TimeSeriesView], list[rrb.TimeSeriesView]]:
    """(measured-and-model views, residual views): one per quantity (per display unit)."""
    import rerun.blueprint as rrb

    groups: dict[str, dict[str, list[str]]] = {}  # group -> display units -> channels
    for ch, u in channels.items():
        groups.setdefault(group_of(ch, u), {}).setdefault(display_units(u)[0], []).append(ch)
    order = sorted(groups, key=lambda g: _GROUP_ORDER.index(g) if g in _GROUP_ORDER else 99)
    live, resid = [], []
    for g in order:
        per_unit = groups[g]
        for du, chans in per_unit.items():
            if len(per_unit) == 1:
                contents = [f"+ /measured/{g}/**", f"+ /model/{g}/**"]
                rcontents = [f"+ /residual/{g}/**"]
            else:  # e.g. coil: current [A] and voltage [V] in views of their own
                contents = [f"+ /{k}/{g}/{c}" for k in ("measured", "model") for c in chans]
                rcontents = [f"+ /residual/{g}/{c}" for c in chans]
            name = f"{g} [{du}]" if len(per_unit) == 1 else f"{g} {', '.join(chans)} [{du}]"
            live.append(rrb.TimeSeriesView(origin="/", contents=contents, name=name))
            resid.append(
                rrb.TimeSeriesView(origin="/", contents=rcontents, name=f"residual {name}")
            )
    return live, resid


def build_blueprint(channels: Mapping[str, str] | None = None, sweep: bool = True) -> rrb.Blueprint:
    """The layout sent at start: one time-series view per quantity (per display unit) with the
    measured and model series overlaid, the residuals (one view per quantity), the sweep curve,
    the setpoints and the step log."""
    import rerun.blueprint as rrb

    live, resid = _series_views(dict(RIG_CHANNELS if channels is None else channels))
    side: list[rrb.View] = (
        [
            rrb.TimeSeriesView(
                origin="/sweep",
                contents=["+ /sweep/flow/**"],
                name="sweep: flow [L/min] (timeline 'step')",
            )
        ]
        if sweep
        else []
    )
    side += [
        rrb.TimeSeriesView(origin="/steps/setpoints", name="setpoints"),
        rrb.TextLogView(origin="/steps/log", name="steps"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*live, name="measured and model", grid_columns=2),
            rrb.Vertical(
                rrb.Grid(*resid, name="residuals (measured - model)", grid_columns=1),
                name="residuals",
            ),
            rrb.Vertical(*side, name="steps and sweep"),
            column_shares=[3, 2, 2],
        ),
        collapse_panels=False,
    )
