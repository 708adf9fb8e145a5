"""The offline report's figures (matplotlib, Agg backend), each a base64 PNG: flow against the
swept variable (Figs 3-7), its error (Fig 9), every model variant (Figs 8-9) and the waveform
overlays of measured against model.
"""

from __future__ import annotations

import base64
import io
import math
from typing import Sequence

import numpy as np

from rig.offline.report_data import (
    AXIS_LABELS,
    ERROR_MIN_LPM,
    FULL,
    PARAMS,
    VARIANT_LABELS,
    SessionReport,
    StepReport,
    Waveform,
    num,
)
from rig.offline.report_sessions import group_key, group_label

AXIS_SCALE = {"accumulator_pa": 1e-6}  # SI -> plotted unit (MPa); others 1
WAVE_PANELS = (
    ("p_ch", 1e-6, "p_ch (MPa)"),
    ("p_h", 1e-6, "p_h (MPa)"),
    ("i_coil", 1.0, "i_coil (A)"),
    ("x_L", 1e3, "x_L (mm)"),
)
WAVE_CYCLES = 5  # pump cycles shown in the waveform overlays


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _style(ax, xlabel: str, ylabel: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, linestyle=":", linewidth=0.6)
    ax.tick_params(direction="in", top=True, right=True)


#: the figures' resolution (dots per inch), as drawn and as laid out: a figure laid out at
#: matplotlib's default 100 and saved at 90 has its text measured twice (tight_layout's renderer
#: and the PNG's), ~20 % of its drawing
DPI = 90


def _laid_out(fig):
    """The figure's subplots fitted to their labels (tight_layout), once: tight_layout leaves a
    placeholder layout engine on the figure, for which savefig draws the whole figure once more
    before it draws the PNG (a third of a figure's drawing; the PNG the same byte for byte)."""
    fig.tight_layout()
    fig.set_layout_engine(None)
    return fig


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    _plt().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def _u(ss: Sequence[StepReport], relative: bool = False) -> list[float]:
    """Each step's measured flow's expanded uncertainty flow_lpm_U (k = 2; 0, no bar, where the
    session has none); relative: as % of the model's flow, for the error figure."""
    out = []
    for s in ss:
        u = num(s.point.measured, "flow_lpm_U")
        if relative:
            model = s.flows_lpm.get(FULL, math.nan)
            u = 100.0 * u / abs(model) if abs(model) >= ERROR_MIN_LPM else math.nan
        out.append(u if math.isfinite(u) else 0.0)
    return out


VARIANT_STYLE = {
    FULL: ("tab:red", "-"),
    "eddy": ("tab:blue", "--"),
    "inertance": ("tab:green", "-."),
    "bulk": ("tab:purple", ":"),
    "prestress": ("tab:orange", (0, (5, 1, 1, 1))),
    PARAMS: ("black", "--"),
}


def _curves(sr: SessionReport) -> list[tuple[str, list[StepReport]]]:
    groups: dict[tuple, list[StepReport]] = {}
    for s in sr.steps:
        groups.setdefault(group_key(s.point, sr.axis), []).append(s)
    out = []
    for key in sorted(groups):
        ss = sorted(groups[key], key=lambda s: getattr(s.point.conditions, sr.axis))
        out.append((group_label(key, sr.axis), ss))
    return out


def _x(s: StepReport, axis: str) -> float:
    return getattr(s.point.conditions, axis) * AXIS_SCALE.get(axis, 1.0)


def _each_curve(plt, sessions: Sequence[SessionReport], axis: str, multi: bool):
    """(session number, colour, label, steps, x) of every curve: one per session and group of
    the other setpoints, colours cycling over all of them."""
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    n = 0
    for si, sr in enumerate(sessions):
        for label, ss in _curves(sr):
            yield (
                si,
                colours[n % len(colours)],
                f"{sr.provenance.name}: {label}" if multi else label,
                ss,
                [_x(s, axis) for s in ss],
            )
            n += 1


def fig_sweep(
    sessions: Sequence[SessionReport], axis: str, variants: Sequence[str], multi: bool
) -> str:
    """Flow against the swept variable: measured (markers) and model (lines), one curve per
    session and group of the other setpoints (Figs 3-7)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=DPI)
    n = 0
    for si, c, lab, ss, x in _each_curve(plt, sessions, axis, multi):
        n += 1
        ax.errorbar(  # the bars: each measured flow's expanded uncertainty (k = 2, issue 28)
            x,
            [num(s.point.measured, "flow_lpm") for s in ss],
            yerr=_u(ss),
            fmt=MARKERS[si % len(MARKERS)],
            color=c,
            markersize=5,
            capsize=2,
            elinewidth=0.8,
            label=f"{lab} measured",
        )
        ax.plot(
            x,
            [s.flows_lpm.get(FULL, math.nan) for s in ss],
            "-",
            color=c,
            linewidth=1.2,
            label=f"{lab} model",
        )
        if PARAMS in variants:
            ax.plot(
                x,
                [s.flows_lpm.get(PARAMS, math.nan) for s in ss],
                "--",
                color=c,
                linewidth=1.0,
                label=f"{lab} model (--params)",
            )
    _style(ax, AXIS_LABELS[axis], "Flow rate (L min$^{-1}$)")
    ax.set_ylim(bottom=0)
    ax.legend(frameon=False, fontsize=6.5, ncol=2 if n > 4 else 1)
    return _png(_laid_out(fig))


def fig_error(
    sessions: Sequence[SessionReport], axis: str, variants: Sequence[str], multi: bool
) -> str:
    """Flow error (measured - model)/model against the swept variable (Fig 9)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=DPI)
    n = 0
    for si, c, lab, ss, x in _each_curve(plt, sessions, axis, multi):
        n += 1
        ax.errorbar(  # the bars: the measured flow's U as % of the model's flow
            x,
            [s.error_pct(FULL) for s in ss],
            yerr=_u(ss, relative=True),
            fmt="-" + MARKERS[si % len(MARKERS)],
            color=c,
            markersize=4,
            capsize=2,
            elinewidth=0.8,
            label=lab,
        )
        if PARAMS in variants:
            ax.plot(
                x,
                [s.error_pct(PARAMS) for s in ss],
                "--",
                color=c,
                linewidth=1.0,
                label=f"{lab} (--params)",
            )
    ax.axhline(0.0, color="0.5", linewidth=0.8)
    _style(ax, AXIS_LABELS[axis], "Flow rate error (%)")
    ax.legend(frameon=False, fontsize=6.5, ncol=2 if n > 4 else 1)
    return _png(_laid_out(fig))


def fig_ablation(sr: SessionReport, variants: Sequence[str], error: bool) -> str:
    """Figs 8 (flow) and 9 (error): every model variant, one panel per group of setpoints."""
    plt = _plt()
    curves = _curves(sr)
    ncol = min(3, len(curves))
    nrow = math.ceil(len(curves) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.3 * ncol, 2.7 * nrow), squeeze=False, dpi=DPI)
    for ax, (label, ss) in zip(axes.flat, curves):
        x = [_x(s, sr.axis) for s in ss]
        if not error:
            ax.errorbar(
                x,
                [num(s.point.measured, "flow_lpm") for s in ss],
                yerr=_u(ss),
                fmt="ko",
                markersize=4,
                markerfacecolor="none",
                capsize=2,
                elinewidth=0.8,
                label="measured",
            )
        for v in variants:
            col, ls = VARIANT_STYLE[v]
            y = [s.error_pct(v) if error else s.flows_lpm.get(v, math.nan) for s in ss]
            ax.plot(
                x, y, color=col, linestyle=ls, marker=".", linewidth=1.1, label=VARIANT_LABELS[v]
            )
        if error:
            ax.axhline(0.0, color="0.5", linewidth=0.8)
        _style(ax, AXIS_LABELS[sr.axis], "Flow error (%)" if error else "Flow (L min$^{-1}$)")
        ax.set_title(label, fontsize=8)
        ax.xaxis.label.set_size(8)
        ax.yaxis.label.set_size(8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(curves) :]:
        ax.set_visible(False)
    axes.flat[0].legend(frameon=False, fontsize=6)
    return _png(_laid_out(fig))


def _decimate(t: np.ndarray, v: np.ndarray, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    if t.size <= n:
        return t, v
    k = int(math.ceil(t.size / n))
    return t[::k], v[::k]


def fig_waveform(w: Waveform, frequency_hz: float) -> str:
    """Measured against model in the step's last WAVE_CYCLES pump cycles (x_L over the whole
    measure window)."""
    plt = _plt()
    panels = [p for p in WAVE_PANELS if p[0] in w.measured]
    fig, axes = plt.subplots(
        len(panels), 1, figsize=(6.4, 1.55 * len(panels) + 0.5), squeeze=False, dpi=DPI
    )
    t1 = w.window.t1_s
    t0 = t1 - WAVE_CYCLES / frequency_hz if frequency_hz > 0 else w.window.t0_s
    for ax, (ch, scale, label) in zip(axes[:, 0], panels):
        lo = w.window.t0_s if ch == "x_L" else t0
        for ser, style, lab in (
            (w.measured[ch], dict(color="k", marker=".", markersize=3, linewidth=0.8), "measured"),
            (w.model[ch], dict(color="tab:red", linewidth=1.2), "model"),
        ):
            sel = (ser.t >= lo) & (ser.t <= t1)
            t, v = _decimate(ser.t[sel], ser.v[sel])
            ax.plot((t - t1) * 1e3, v * scale, label=lab, **style)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, linestyle=":", linewidth=0.6)
        ax.tick_params(direction="in", top=True, right=True, labelsize=7)
    axes[-1, 0].set_xlabel("Time before the end of the measure window (ms)", fontsize=8)
    axes[0, 0].legend(frameon=False, fontsize=7, loc="upper right")
    return _png(_laid_out(fig))


def draw_waveforms(sessions: Sequence[SessionReport]) -> None:
    """Every waveform overlay drawn now, kept as its `png` (they need no model run)."""
    for sr in sessions:
        freq = {s.point.index: s.point.conditions.frequency_hz for s in sr.steps}
        for w in sr.waveforms:
            w.png = fig_waveform(w, freq[w.index])
