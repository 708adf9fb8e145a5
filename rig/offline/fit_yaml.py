"""The fitted parameter file `rig fit` writes (`fitted_yaml`): the fitted set in the nominal
layout, with a top-level `fit` key saying how and from which sessions. Importable from
`rig.offline.fit`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from model.params import ParameterSet

if TYPE_CHECKING:
    from rig.offline.fit import FitResult


def _fitted_set(result: FitResult, base_text: str | None) -> ParameterSet:
    """The sessions' parameter set (nominal, then `base_text`) with the fitted values, each
    clipped to its range and sourced to the fit."""
    ps = ParameterSet()
    if base_text:
        nominal = ps.params()
        ps.override_text(base_text, "the sessions' parameter file")
        for name in ps.specs:  # say "overridden" only where the sessions' file differs
            if getattr(nominal, name) == getattr(ps.params(), name):
                ps.sources[name] = ps.path.name
    srcs = "; ".join(f"{Path(s.path).name} sha256:{s.sha256[:12]}" for s in result.sessions)
    for fp in result.parameters:
        v = min(max(fp.fitted, fp.lo), fp.hi)
        ps.override(
            {fp.name: float(f"{v:.12g}")},
            f"rig fit: {fp.fitted:.6g} +- {fp.std_error:.2g} (1 s.e.) from {srcs}",
        )
    return ps


def _fit_meta(result: FitResult, command: str) -> dict[str, Any]:
    """The `fit` key: method, standard errors, sessions, residuals, correlation, settings."""
    meta: dict[str, Any] = {
        "method": (
            "scipy.optimize.least_squares (trf) on model - measured flow [L/min] per step"
            + (
                f" and the phase-aligned {', '.join(result.options.waveform_channels)}"
                " waveforms (flow-equivalent weight, one time shift per step)"
                if result.options.waveforms
                else ""
            )
            + "; bounds: each parameter's range"
        ),
        "std_error": "cov = s^2 (J^T J)^-1 at the solution, s^2 = SSR/(n - p); 1 standard error, "
        "in the parameter's unit",
        "parameters": [fp.name for fp in result.parameters],
        "sessions": [
            {"path": s.path, "sha256": s.sha256, "protocol": s.protocol, "steps_used": s.steps_used}
            for s in result.sessions
        ],
        "rms_flow_residual_before_lpm": float(f"{result.rms_before_lpm:.6g}"),
        "rms_flow_residual_after_lpm": float(f"{result.rms_after_lpm:.6g}"),
        "n_residuals": result.n_residuals,
        "dof": result.dof,
        "s2_lpm2": float(f"{result.s2:.6g}") if math.isfinite(result.s2) else None,
        "correlation": [
            [round(x, 4) if math.isfinite(x) else None for x in row] for row in result.correlation
        ],
        "rtol": result.options.rtol,
        "fd_rel_step": result.options.fd_rel_step,
        "model_evaluations": result.model_evaluations,
        "converged": result.success,
        "message": result.message,
    }
    if command:
        meta["command"] = command
    return meta


def _head(result: FitResult) -> str:
    """The file's comment lines: what was fitted, from which sessions."""
    return (
        "# MEHA model parameters identified by `rig fit` (nominal layout; load with --params).\n"
        "# Fitted: "
        + ", ".join(
            f"{fp.name} = {fp.fitted:.6g} +- {fp.std_error:.2g}"
            f"{'' if fp.unit == '1' else ' ' + fp.unit}"
            for fp in result.parameters
        )
        + "\n"
        "# From: " + "; ".join(f"{s.path} (sha256 {s.sha256})" for s in result.sessions) + "\n"
    )


def fitted_yaml(result: FitResult, base_text: str | None = None, command: str = "") -> str:
    """The fitted parameter set in the nominal layout (every parameter: value, unit, range,
    source; the fitted ones also `std_error`, in their unit) with a top-level `fit` key
    (skipped by the loader) saying how and from which sessions (path, SHA-256)."""
    import yaml
    from model.params import FIT_METADATA_KEY

    ps = _fitted_set(result, base_text)
    doc = yaml.safe_load(ps.to_yaml())
    for fp in result.parameters:
        group = ps.specs[fp.name].group
        doc[group][fp.name]["std_error"] = (
            float(f"{fp.std_error:.6g}") if math.isfinite(fp.std_error) else None
        )  # the strict reader refuses .inf/.nan
        doc[group][fp.name]["start"] = float(f"{fp.start:.12g}")
    body = yaml.safe_dump(doc, sort_keys=False, width=200)
    meta = _fit_meta(result, command)
    return (
        _head(result) + body + yaml.safe_dump({FIT_METADATA_KEY: meta}, sort_keys=False, width=200)
    )
