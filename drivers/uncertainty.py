"""Each channel's uncertainty budget, from its instrument's data sheet (GUM, type B), and how a
budget is combined into the uncertainty of one reading. Pure: no I/O, no rig (docs/uncertainty.md).

A budget is a list of components. Each component is a bound on an error, as a data sheet gives it:

* `value` in `unit`: "% of span" (of the channel's measuring span, in SI units), "% of reading",
  or the channel's own SI units (an absolute bound, e.g. a resolution);
* `distribution`: rectangular (the value is the half-width a of a bound +-a: u = a/sqrt(3)),
  triangular (u = a/sqrt(6)) or normal (the value is an expanded uncertainty U at coverage factor
  `k`: u = U/k, e.g. a calibration certificate's U at k = 2);
* `source`: where the figure comes from (manual and page), `assumed` when no data sheet gave it
  ([A], a typical figure for the class of instrument, to be replaced by the bench's own);
* `calibrated`: the component a calibration measures (the accuracy, non-linearity): a channel
  with a calibration record (its certificate's U) drops these and takes the calibration's U instead.

Combined standard uncertainty of a reading x: u_c(x) = sqrt(sum_i u_i(x)^2) (components taken as
uncorrelated); expanded U(x) = k * u_c(x), k = 2 (about 95 % for a near-normal combination).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

Distribution = Literal["rectangular", "triangular", "normal"]
DISTRIBUTIONS: tuple[str, ...] = ("rectangular", "triangular", "normal")
SPAN = "% of span"
READING = "% of reading"
#: the divisor that turns a half-width (rectangular, triangular) into a standard uncertainty
_DIVISOR = {"rectangular": math.sqrt(3.0), "triangular": math.sqrt(6.0)}
#: the coverage factor of an expanded uncertainty (GUM; about 95 % coverage)
K_EXPANDED = 2.0
#: the bench's temperature against the transmitters' reference temperature: +-5 K [A]
DELTA_T_K = 5.0


@dataclass(frozen=True)
class Component:
    name: str
    value: float
    unit: str  # SPAN, READING or the channel's SI units
    distribution: Distribution
    source: str
    assumed: bool = False
    k: float = K_EXPANDED  # normal only: value = k * u
    calibrated: bool = False  # replaced by a calibration's U

    def bound(self, reading: float, span: float | None) -> float:
        """The component's value in the channel's SI units at this reading."""
        if self.unit == SPAN:
            if span is None:
                raise ValueError(f"component {self.name} is in % of span, and no span is given")
            return self.value / 100.0 * span
        if self.unit == READING:
            return self.value / 100.0 * abs(reading)
        return self.value

    def standard(self, reading: float, span: float | None) -> float:
        """Its standard uncertainty u_i at this reading, SI units."""
        b = self.bound(reading, span)
        return b / self.k if self.distribution == "normal" else b / _DIVISOR[self.distribution]

    def to_json(self) -> dict[str, object]:
        d: dict[str, object] = {
            "name": self.name,
            "value": self.value,
            "unit": self.unit,
            "type": "B",
            "distribution": self.distribution,
            "source": self.source,
            "assumed": self.assumed,
        }
        if self.distribution == "normal":
            d["k"] = self.k
        if self.calibrated:
            d["replaced_by_calibration"] = True
        return d


@dataclass(frozen=True)
class Budget:
    """One channel's budget: its components, the span `% of span` refers to (SI units)."""

    channel: str
    units: str
    product: str
    span: float | None
    components: tuple[Component, ...]
    calibration: str | None = None  # the certificate whose U replaced the calibrated terms

    def standard_uncertainty(self, reading: float) -> float:
        """u_c(reading) = sqrt(sum u_i^2), SI units."""
        return math.sqrt(sum(c.standard(reading, self.span) ** 2 for c in self.components))

    def expanded(self, reading: float, k: float = K_EXPANDED) -> float:
        """U(reading) = k u_c(reading), SI units."""
        return k * self.standard_uncertainty(reading)

    def with_calibration(self, value: float, unit: str, k: float, certificate: str) -> "Budget":
        """The budget of a calibrated channel: the components a calibration measures replaced by
        its expanded uncertainty U (normal, coverage factor k), the others kept."""
        kept = tuple(c for c in self.components if not c.calibrated)
        cal = Component(
            "calibration",
            value,
            unit,
            "normal",
            f"calibration certificate {certificate or '(no certificate id)'}",
            k=k,
        )
        return replace(self, components=kept + (cal,), calibration=certificate or "")

    def to_json(self) -> dict[str, object]:
        return {
            "units": self.units,
            "product": self.product,
            "span": self.span,
            "k": K_EXPANDED,
            "calibration": self.calibration,
            "components": [c.to_json() for c in self.components],
        }


def _c(name: str, value: float, unit: str, source: str, **kw) -> Component:
    return Component(name, value, unit, kw.pop("distribution", "rectangular"), source, **kw)


_NOT_FOUND = "not in the stored data sheets searched (issue 28): a typical figure for the class [A]"
_TEMP = f"x {DELTA_T_K:g} K from the reference temperature [A]"


def _pressure(acc: float, lin: float, tc10k: float, product: str) -> tuple[Component, ...]:
    """A CiA 404 transmitter: accuracy and non-linearity in % of span, the temperature
    coefficient in % of span per 10 K, the resolution of 3 decimals in bar (100 Pa) [A]."""
    return (
        _c("accuracy", acc, SPAN, f"{product}: {_NOT_FOUND}", assumed=True, calibrated=True),
        _c("non_linearity", lin, SPAN, f"{product}: {_NOT_FOUND}", assumed=True, calibrated=True),
        _c(
            "temperature",
            tc10k * DELTA_T_K / 10.0,
            SPAN,
            f"{product}: {tc10k:g} % of span / 10 K {_TEMP}; {_NOT_FOUND}",
            assumed=True,
        ),
        _c(
            "resolution",
            50.0,
            "Pa",
            "0x6132 = 3 decimals in bar: a step of 100 Pa, half-width 50 Pa "
            "(drivers/canopen/sim/products.py) [A]",
            assumed=True,
        ),
    )


_PROMASS = "E+H Proline Promass 83 BA (manualslib.de/manual/890063, p. 119, 'Max. Messabweichung')"
_PROMASS_ZERO = (
    "zero-point stability, by nominal diameter (Promass 83 F DN 25: 0.54 kg/h, manualslib.fr/manual/"
    "532398 p. 98): DN 8 about 0.030 kg/h, in oil of 870 kg/m^3 [A]"
)
_TS = "Temposonics E-Series CANopen manual (easymanua.ls/mts-sensors/temposonics-e-series p. 33)"
_MON = "HUBERT A1230 current/voltage monitor factor: not in any source found (INSTRUMENTS.md §2)"
_AI = "esd CAN-CBX-AI420 (CiA 401, 20 bit): accuracy not in the stored manual pages [A]"

#: product -> channel group -> its data-sheet components (a span, where needed, from the rig)
PRODUCTS: dict[str, dict[str, tuple[Component, ...]]] = {
    "DANFOSS_DST_P92C": {"pressure": _pressure(0.5, 0.2, 0.1, "Danfoss DST P92C")},
    "WIKA_D20_9": {"pressure": _pressure(0.1, 0.05, 0.1, "WIKA D-20-9")},
    "JUMO_CANTRANS_P": {"pressure": _pressure(0.5, 0.2, 0.15, "JUMO CANtrans p")},
    "TEMPOSONICS_E": {
        "position": (
            _c(
                "resolution",
                0.5e-6,
                "m",
                f"0x6005:01 position step 1 um (as the sensor reads it; {_TS}): half-width 0.5 um",
            ),
            _c(
                "non_linearity",
                0.02,
                SPAN,
                f"of the stroke (magnetostrictive, +-0.02 % F.S.): {_NOT_FOUND}",
                assumed=True,
                calibrated=True,
            ),
        ),
        "velocity": (
            _c(
                "resolution",
                0.5e-4,
                "m/s",
                f"0x6005:02 velocity step 0.1 mm/s ({_TS}): half-width 0.05 mm/s",
            ),
            _c("accuracy", 1.0, READING, f"velocity: {_NOT_FOUND}", assumed=True, calibrated=True),
        ),
    },
    "A1230_MONITOR": {
        "coil": (
            _c("monitor_factor", 1.0, READING, f"{_MON} [A]", assumed=True, calibrated=True),
            _c("module_accuracy", 0.1, SPAN, f"{_AI}; span the module's +-10 V", assumed=True),
        )
    },
    "PROMASS_83": {
        "flow": (
            _c("accuracy", 0.10, READING, f"{_PROMASS}: +-0.10 % o.r., liquids", calibrated=True),
            _c("zero_stability", 0.030 / 3600.0 / 870.0, "m^3/s", _PROMASS_ZERO, assumed=True),
        ),
        "volume": (
            _c(
                "accuracy",
                0.10,
                READING,
                f"{_PROMASS}: the totalizer of that flow",
                calibrated=True,
            ),
        ),
    },
}

#: the product of each channel unless the rig file names one (the built-in simulated rig's)
DEFAULT_PRODUCT: dict[str, str] = {
    "p_ch": "DANFOSS_DST_P92C",
    "p_h": "DANFOSS_DST_P92C",
    "p_l": "WIKA_D20_9",
    "p_acc": "WIKA_D20_9",
    "x_L": "TEMPOSONICS_E",
    "v_L": "TEMPOSONICS_E",
    "i_coil": "A1230_MONITOR",
    "u_coil": "A1230_MONITOR",
    "flow": "PROMASS_83",
    "volume": "PROMASS_83",
}
#: the stroke the position's % of span refers to, unless the rig file gives one [A]
DEFAULT_STROKE_M = 0.1


def product_components(product: str, group: str) -> tuple[Component, ...]:
    """The data-sheet components of `product` for a channel of `group`; ValueError naming what
    is allowed where the product does not measure that."""
    groups = PRODUCTS.get(product)
    if groups is None:
        raise ValueError(f"product {product!r} is not known (one of {', '.join(PRODUCTS)})")
    comps = groups.get(group)
    if comps is None:
        fits = [p for p, g in PRODUCTS.items() if group in g]
        raise ValueError(
            f"product {product} does not measure {group} (for {group}: {', '.join(fits)})"
        )
    return comps


def combine(components: tuple[Component, ...], reading: float, span: float | None) -> float:
    """u_c = sqrt(sum u_i^2) of these components at a reading (SI units)."""
    return math.sqrt(sum(c.standard(reading, span) ** 2 for c in components))


#: the cylinder's effective area A_L, which turns dx_L/dt into a flow: calibrated against the
#: paper's blocked loads and flow-vs-load lines (model/parameters.yaml); the bound is the
#: resolution that calibration was made to [A] (a bench measures its bore and rod instead)
AREA_L = Component(
    "effective_area",
    0.5,
    READING,
    "rectangular",
    "A_L, model/parameters.yaml (calibrated against Figs 4-5): +-0.5 % [A]",
    assumed=True,
)
#: the rig clock's rate, which scales a window's length: the adapters' crystal, +-100 ppm [A]
CLOCK = Component(
    "clock_rate", 0.01, READING, "rectangular", "rig clock rate +-100 ppm [A]", assumed=True
)


def law(terms: list[tuple[float, float]]) -> float:
    """The GUM's law of propagation (JCGM 100 5.1.2), inputs uncorrelated: u_c(y) =
    sqrt(sum (c_i u_i)^2) over (sensitivity c_i = dy/dx_i, standard uncertainty u_i); NaN where
    a term is not finite."""
    return math.sqrt(sum((c * u) ** 2 for c, u in terms))


def draw(
    component: Component, reading: float, span: float | None, rng: np.random.Generator, n: int
) -> np.ndarray:
    """n errors drawn from a component's distribution at a reading (JCGM 101 6.4): rectangular
    on +-a, triangular on +-a, normal with u = U/k. SI units; rng a numpy Generator."""
    a = component.bound(reading, span)
    if component.distribution == "rectangular":
        return rng.uniform(-a, a, n)
    if component.distribution == "triangular":
        return rng.triangular(-a, 0.0, a, n)
    return rng.normal(0.0, a / component.k, n)


def draw_budget(budget: Budget, reading: float, rng: np.random.Generator, n: int) -> np.ndarray:
    """n errors of a reading drawn from every component of its budget, summed."""
    out = np.zeros(n)
    for c in budget.components:
        out += draw(c, reading, budget.span, rng, n)
    return out


@dataclass(frozen=True)
class MonteCarlo:
    """A Monte Carlo propagation's outcome (JCGM 101 7.5-7.7): the estimate (the mean of the
    model's values), its standard uncertainty, the probabilistically symmetric 95 % interval."""

    estimate: float
    u: float
    low: float
    high: float
    n: int


def monte_carlo(
    f: Callable[[dict[str, np.ndarray]], np.ndarray],
    inputs: dict[str, Callable[[np.random.Generator, int], np.ndarray]],
    n: int = 200_000,
    seed: int = 0,
) -> MonteCarlo:
    """Propagate the inputs' distributions through f (JCGM 101): n draws of every input (each a
    function (rng, n) -> n values, seeded), y = f(draws), vectorised."""
    rng = np.random.default_rng(seed)
    y = np.asarray(f({k: d(rng, n) for k, d in inputs.items()}), float)
    lo, hi = np.quantile(y, [0.025, 0.975])
    return MonteCarlo(float(y.mean()), float(y.std(ddof=1)), float(lo), float(hi), n)
