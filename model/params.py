"""Model parameters: one typed, immutable object loaded from a YAML data file.

The nominal file (`parameters.yaml` beside this module) gives every parameter with its value, unit,
source and allowed range. Values are converted to SI on loading; the `Params` object holds SI only.
Overrides come from a file (the same layout, or a flat `name: value` mapping in the nominal units)
or from `NAME=VALUE` strings; every override is checked against the allowed range.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import yaml

from . import yamlsafe

# unit as written in the parameter file -> factor to SI
UNIT_TO_SI: dict[str, float] = {
    "1": 1.0,
    "mm": 1e-3,
    "m": 1.0,
    "GPa": 1e9,
    "MPa": 1e6,
    "Pa": 1.0,
    "kg": 1.0,
    "H/m": 1.0,
    "N s/m": 1.0,
    "N/m": 1.0,
    "N": 1.0,
    "kg/m^3": 1.0,
    "A/V": 1.0,
    "Hz": 1.0,
    "s": 1.0,
    "Ohm m": 1.0,
    "A/m": 1.0,
    "Pa s": 1.0,
    "m^2": 1.0,
    "m^3": 1.0,
    "m/s": 1.0,
    "m/s^2": 1.0,
}


#: top-level key of a parameter file that holds metadata, not parameters (`rig fit` writes how and
#: from which sessions its values were identified there); overrides skip it
FIT_METADATA_KEY = "fit"


class ParameterError(ValueError):
    """A parameter file or override is wrong; the message names the file, the parameter and the range."""


@dataclass(frozen=True, slots=True)
class Params:
    """All model parameters, SI units. Field names follow the paper's symbols (see parameters.yaml)."""

    # Table 1
    r_G: float
    l_G: float
    mu_G: float
    mu0: float
    N: float
    E_G: float
    c_G: float
    m_G: float
    m_p: float
    L_p: float
    r_ch: float
    beta_f: float
    w: float
    rho: float
    h_R: float
    # electrical-magnetic
    K: float
    fn_amp: float
    zeta: float
    T_lead: float
    k_f: float
    rho_G: float
    k_L: float
    Ms: float
    a_JA: float
    k_JA: float
    alpha: float
    c_JA: float
    # magneto-elastic
    lam_s: float
    sig0: float
    sig_opt: float
    sig_max: float
    c_p: float
    k_d: float
    k_s: float
    # elastic-hydraulic
    mu_f: float
    dV_air: float
    p_atm: float
    p_min: float
    c_d: float
    A_port: float
    A_R: float
    m_R: float
    k_R: float
    c_R: float
    k_seat: float
    c_seat: float
    p_tr: float
    l_th: float
    D_th: float
    l_r: float
    D_r: float
    l_tl: float
    D_tl: float
    xi_sum: float
    V_th: float
    V_tl: float
    V_g0: float
    n_poly: float
    # hydraulic-mechanical
    A_L: float
    l_0: float
    m_pist: float
    c_L: float
    F_s: float
    v_min: float
    g: float

    # -- derived quantities (SI) --
    @property
    def A_G(self) -> float:
        """GMM rod cross-section (eq 6)."""
        return math.pi * self.r_G**2

    @property
    def A_p(self) -> float:
        """Pump piston / chamber cross-section (eqs 7, 19, 20)."""
        return math.pi * self.r_ch**2

    @property
    def k_G(self) -> float:
        """Rod stiffness k_G = E_G A_G / l_G (ERRATA)."""
        return self.E_G * self.A_G / self.l_G

    @property
    def tau_eddy(self) -> float:
        """Eddy-current time constant of eq 2: mu0 mu_G R_G^2 / (4 k_L rho_G)."""
        return self.mu0 * self.mu_G * self.r_G**2 / (4.0 * self.k_L * self.rho_G)

    def replace(self, **changes: float) -> "Params":
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in fields(Params))


@dataclass(frozen=True, slots=True)
class ParamSpec:
    name: str
    unit: str
    lo: float
    hi: float
    source: str
    group: str

    def to_si(self, v: float) -> float:
        return v * UNIT_TO_SI[self.unit]

    def from_si(self, v: float) -> float:
        return v / UNIT_TO_SI[self.unit]


def nominal_path() -> Path:
    return Path(str(resources.files("model").joinpath("parameters.yaml")))


def _read_yaml(path: Path) -> yamlsafe.YamlValue:
    """A parameter file read by the strict reader (model/yamlsafe.py: no anchors or aliases,
    nesting bounded, UTF-8 text only, every number finite)."""
    try:
        text = yamlsafe.read_text(path)
    except OSError as e:
        raise ParameterError(f"{path}: cannot read parameter file ({e.strerror or e})") from None
    except yamlsafe.YamlInputError as e:
        raise ParameterError(e.located(path)) from None
    return _parse_yaml(text, str(path))


def _parse_yaml(text: str, origin: str) -> yamlsafe.YamlValue:
    try:
        return yamlsafe.load_text(text).data
    except yamlsafe.YamlInputError as e:
        raise ParameterError(e.located(origin)) from None


def _parse_nominal(path: Path) -> tuple[dict[str, ParamSpec], dict[str, float]]:
    doc = _read_yaml(path)
    if not isinstance(doc, dict):
        raise ParameterError(f"{path}: expected a mapping of groups of parameters")
    specs: dict[str, ParamSpec] = {}
    values: dict[str, float] = {}
    for group, entries in doc.items():
        if not isinstance(entries, dict):
            raise ParameterError(f"{path}: group '{group}' must be a mapping of parameters")
        for name, e in entries.items():
            where = f"{path}: parameter '{group}.{name}'"
            if not isinstance(e, dict) or not {"value", "unit", "range", "source"} <= set(e):
                raise ParameterError(f"{where}: needs value, unit, range and source")
            unit, rng = e["unit"], e["range"]
            if not isinstance(unit, str) or unit not in UNIT_TO_SI:
                raise ParameterError(
                    f"{where}: unknown unit '{unit}' (known: {', '.join(UNIT_TO_SI)})"
                )
            lo, hi = rng if isinstance(rng, list) and len(rng) == 2 else (None, None)
            if not (
                isinstance(lo, (int, float))
                and isinstance(hi, (int, float))
                and not isinstance(lo, bool)
                and not isinstance(hi, bool)
            ):
                raise ParameterError(
                    f"{where}: range must be [min, max], two numbers (got {rng!r})"
                )
            key = str(name)
            specs[key] = ParamSpec(key, unit, float(lo), float(hi), str(e["source"]), str(group))
            values[key] = _check_value(specs[key], e["value"], where)
    missing = set(PARAM_NAMES) - set(specs)
    extra = set(specs) - set(PARAM_NAMES)
    if missing or extra:
        raise ParameterError(
            f"{path}: parameter set does not match the model "
            f"(missing: {sorted(missing)}, unknown: {sorted(extra)})"
        )
    return specs, values


def _check_value(spec: ParamSpec, raw: Any, where: str) -> float:
    u = "" if spec.unit == "1" else f" {spec.unit}"
    try:
        v = float(raw)
    except (TypeError, ValueError):
        raise ParameterError(
            f"{where}: value {raw!r} is not a number (allowed: {spec.lo:g} to {spec.hi:g}{u})"
        ) from None
    if not math.isfinite(v) or not (spec.lo <= v <= spec.hi):
        raise ParameterError(
            f"{where}: value {v:g}{u} is outside the allowed range {spec.lo:g} to {spec.hi:g}{u}"
        )
    return spec.to_si(v)


class ParameterSet:
    """The nominal specs plus the current values; builds immutable `Params`."""

    def __init__(self, path: Path | None = None):
        self.path = Path(path) if path else nominal_path()
        self.specs, self._si = _parse_nominal(self.path)
        self.sources: dict[str, str] = {n: f"{self.path.name}" for n in self._si}

    def override(self, values: Mapping[str, Any], origin: str) -> "ParameterSet":
        """Apply overrides given in the nominal units of each parameter."""
        for name, raw in values.items():
            if name not in self.specs:
                close = difflib.get_close_matches(str(name), self.specs, n=1, cutoff=0.5)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise ParameterError(
                    f"{origin}: unknown parameter '{name}'{hint}; "
                    f"known parameters: {', '.join(sorted(self.specs))}"
                )
            spec = self.specs[name]
            self._si[name] = _check_value(spec, raw, f"{origin}: parameter '{name}'")
            self.sources[name] = origin
        return self

    def override_file(self, path: Path) -> "ParameterSet":
        return self._override_doc(_read_yaml(Path(path)), str(path))

    def override_text(self, text: str, origin: str) -> "ParameterSet":
        """Overrides from YAML text (e.g. the parameter file stored verbatim in a session)."""
        return self._override_doc(_parse_yaml(text, origin), origin)

    def _override_doc(self, doc: Any, path: str) -> "ParameterSet":
        if not isinstance(doc, dict):
            raise ParameterError(
                f"{path}: expected a mapping 'name: value' or groups of parameters"
            )
        flat: dict[str, Any] = {}
        for key, val in doc.items():
            if key == FIT_METADATA_KEY and key not in self.specs:  # metadata of `rig fit`
                continue
            if isinstance(val, dict) and key not in self.specs:  # grouped layout
                for name, e in val.items():
                    flat[name] = e.get("value") if isinstance(e, dict) else e
            elif isinstance(val, dict):
                flat[key] = val.get("value")
            else:
                flat[key] = val
        return self.override(flat, path)

    def override_strings(self, items: list[str] | tuple[str, ...]) -> "ParameterSet":
        parsed: dict[str, Any] = {}
        for item in items:
            if "=" not in item:
                raise ParameterError(f"--set {item!r}: expected NAME=VALUE")
            k, v = item.split("=", 1)
            parsed[k.strip()] = v.strip()
        return self.override(parsed, "--set")

    def params(self) -> Params:
        return Params(**self._si)

    def to_yaml(self) -> str:
        """The current values in the nominal layout (units as in the nominal file)."""
        doc: dict[str, dict[str, Any]] = {}
        for name, spec in self.specs.items():
            doc.setdefault(spec.group, {})[name] = {
                "value": float(f"{spec.from_si(self._si[name]):.12g}"),
                "unit": spec.unit,
                "range": [spec.lo, spec.hi],
                "source": spec.source
                if self.sources[name] == self.path.name
                else f"{spec.source}; overridden by {self.sources[name]}",
            }
        return yaml.safe_dump(doc, sort_keys=False, width=200)


def load_params(
    path: Path | str | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    base: Path | str | None = None,
) -> Params:
    """Nominal parameters, then the override file `path`, then `NAME=VALUE` strings."""
    ps = ParameterSet(Path(base) if base else None)
    if path:
        ps.override_file(Path(path))
    if overrides:
        ps.override_strings(overrides)
    return ps.params()
