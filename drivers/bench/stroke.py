"""The cylinder's travel as the rig file gives it: where its end stops are in x_L's coordinates,
where x_L trips (an end, or the position sensor's range, less the margin) and where a re-centre
brings the piston. Pure geometry: the rig file validates with it (rigfile.py), the simulated
plant takes its end stops from it, the runner plans each step's travel against it (rig/run/stroke.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from drivers.bench.rigfile_channels import Cylinder

__all__ = ["Travel", "travel", "travel_of"]


@dataclass(frozen=True)
class Travel:
    """The cylinder's travel [m, x_L's coordinates]: end stops low_end_m..high_end_m; x_L trips
    outside low_m..high_m (the ends and the sensor's range, less margin_m); a re-centre brings
    x_L to recentre_to_m."""

    low_end_m: float
    high_end_m: float
    low_m: float
    high_m: float
    margin_m: float
    recentre_to_m: float
    recentre: str = "prompt"

    @property
    def stroke_m(self) -> float:
        return self.high_end_m - self.low_end_m

    def room_m(self, x_m: float, direction: int) -> float:
        """How far the piston may move from x_m before x_L trips: towards high_m (direction
        +1) or towards low_m (-1)."""
        return self.high_m - x_m if direction >= 0 else x_m - self.low_m

    def inside(self, x_m: float) -> bool:
        return self.low_m <= x_m <= self.high_m

    def describe(self) -> str:
        return (
            f"stroke {self.stroke_m:.3f} m (end stops at x_L {self.low_end_m:.3f} .. "
            f"{self.high_end_m:.3f} m; trips outside {self.low_m:.3f} .. {self.high_m:.3f} m; "
            f"re-centred to {self.recentre_to_m:.3f} m by {self.recentre})"
        )


def travel(cyl: Cylinder, range_m: tuple[float, float] | None) -> Travel:
    """The travel of a rig file's `cylinder` with the position sensor's `range_m` (None: it
    covers the stroke). Raises ValueError if nothing is left to move in, or the re-centre
    position is where x_L trips."""
    lo_end = cyl.low_end_m if cyl.low_end_m is not None else -cyl.stroke_m / 2
    hi_end = lo_end + cyl.stroke_m
    lo, hi = lo_end, hi_end
    if range_m is not None:
        lo, hi = max(lo, range_m[0]), min(hi, range_m[1])
    lo, hi = lo + cyl.margin_m, hi - cyl.margin_m
    if not lo < hi:
        raise ValueError(
            f"cylinder: nothing left to move in: the stroke x_L {lo_end:g} .. {hi_end:g} m"
            + (f" and position.range_m {list(range_m)} m" if range_m is not None else "")
            + f" less margin_m {cyl.margin_m:g} m at each end"
        )
    to = cyl.recentre_to_m if cyl.recentre_to_m is not None else (lo_end + hi_end) / 2
    if not lo <= to <= hi:
        raise ValueError(
            f"cylinder.recentre_to_m = {to:g} m is outside {lo:g} .. {hi:g} m (where x_L "
            f"trips: the stroke and the position sensor's range less margin_m)"
        )
    return Travel(lo_end, hi_end, lo, hi, cyl.margin_m, to, cyl.recentre)


def travel_of(config: RigConfig) -> Travel:
    """The travel of a (validated) rig file."""
    return travel(config.cylinder, config.position.range_m)
