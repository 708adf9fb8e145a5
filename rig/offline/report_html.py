"""The offline report as one self-contained HTML page (`report_html`): provenance side by side,
the sweep figures, and per session its steps, model variants, residual statistics and waveforms;
figures inline as base64 PNG, no external URL.
"""

from __future__ import annotations

import html
import math
from typing import Any, Sequence

from rig.offline.executor import ABLATIONS
from rig.offline.report_data import (
    AXIS_LABELS,
    FULL,
    PARAMS,
    SETPOINTS,
    VARIANT_LABELS,
    Provenance,
    Report,
    SessionReport,
    Stats,
)
from rig.offline.report_figures import fig_ablation, fig_error, fig_sweep, fig_waveform
from rig.offline.report_json import variant_summary
from rig.offline.report_render import FigureBatch

AXIS_FIGS = {"frequency_hz": "Figs 3, 6, 7", "load_kg": "Figs 4, 5"}

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;
max-width:1150px;color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.6em}h2{margin-top:2em;border-bottom:1px solid #ccc}h3{margin-top:1.4em}
table{border-collapse:collapse;font-size:.82em;margin:.6em 0}
td,th{border:1px solid #ccc;padding:.2em .45em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}
.bad{color:#b00;font-weight:bold}.note{color:#555;font-size:.9em}
figure{margin:1em 0}figcaption{font-size:.85em;color:#444}
img{max-width:100%;height:auto;border:1px solid #eee}
.side{display:flex;gap:1.5em;flex-wrap:wrap}.side>div{flex:1 1 420px;min-width:0}
"""

#: marks each image as loaded (naturalWidth > 0) in the DOM: tests render the page in headless
#: Chromium and read these attributes
LOAD_SCRIPT = """
<script>
function markImages(){var im=document.images,ok=0;for(var k=0;k<im.length;k++){
var g=im[k].complete&&im[k].naturalWidth>0;im[k].setAttribute('data-loaded',g?'1':'0');if(g)ok++;}
document.body.setAttribute('data-images-total',String(im.length));
document.body.setAttribute('data-images-loaded',String(ok));}
window.addEventListener('load',markImages);
</script>
"""


def _e(x: object) -> str:
    return html.escape(str(x))


def _f(x: Any, fmt: str = ".4g") -> str:  # a number, or anything shown as text
    if x is None:
        return "–"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return _e(x)
    return "–" if not math.isfinite(v) else format(v, fmt)


def _table(head: Sequence[str], rows: Sequence[Sequence[object]], left: int = 0) -> str:
    h = "".join(f"<th{' class=l' if j < left else ''}>{_e(c)}</th>" for j, c in enumerate(head))
    body = "".join(
        "<tr>"
        + "".join(f"<td{' class=l' if j < left else ''}>{c}</td>" for j, c in enumerate(r))
        + "</tr>"
        for r in rows
    )
    return f"<table><tr>{h}</tr>{body}</table>"


def _img(b64: str, caption: str, alt: str) -> str:
    return (
        f'<figure><img alt="{_e(alt)}" src="data:image/png;base64,{b64}">'
        f"<figcaption>{caption}</figcaption></figure>"
    )


def _provenance_html(pv: Provenance) -> str:
    st = pv.status
    cls = "" if st == "completed" else " class=bad"
    rows = [
        ("file", _e(pv.path)),
        ("protocol", _e(f"{pv.protocol} — {pv.description}")),
        ("status", f"<span{cls}>{_e(st)}</span>" + (f": {_e(pv.reason)}" if pv.reason else "")),
        ("steps completed", f"{pv.steps_completed} of {pv.n_steps}"),
        ("started / ended (UTC)", _e(f"{pv.started_utc} / {pv.ended_utc or '–'}")),
        ("duration", f"{_f(pv.duration_s, '.1f')} s"),
        ("rig", _e(f"{pv.rig}" + (f" (simulated, {_clock_label(pv)})" if pv.simulated else ""))),
        ("package version / git commit", _e(f"{pv.package_version} / {pv.git_commit or '–'}")),
        ("host", _e(pv.host)),
        ("the twin's verdict", _criterion_label(pv.model_criterion)),
    ]
    for name, d in pv.files.items():
        ok = "" if d["verified"] else " <span class=bad>(does not match its stored hash)</span>"
        rows.append((f"/meta/{name} SHA-256", f"<code>{_e(d['sha256'])}</code>{ok}"))
    out = _table(["", ""], [(_e(a), b) for a, b in rows], left=2)
    if pv.stopped_at:
        sa = pv.stopped_at
        where = (
            f"step {sa['step']} ({sa['step_status']})"
            if sa.get("step") is not None
            else "before any step"
        )
        out += f"<p class=bad>Stopped at {_e(where)}: {_e(sa.get('reason') or 'no reason recorded')}</p>"
        if sa.get("events"):
            out += _table(
                ["t (s)", "step", "kind", "message"],
                [
                    (_f(e["t_s"], ".3f"), e["step"], _e(e["kind"]), _e(e["message"]))
                    for e in sa["events"]
                ],
                left=0,
            )
    return out


def _steps_html(sr: SessionReport, variants: Sequence[str]) -> str:
    head = [
        "step",
        "f (Hz)",
        "Vpp (V)",
        "bias (V)",
        "acc (MPa)",
        "load (kg)",
        "measured (L/min)",
        "meter (L/min)",
        "live twin (L/min)",
        "model (L/min)",
        "error (%)",
        "E_n",
        "U's top contributors",
    ]
    abl = [v for v in variants if v in ABLATIONS]
    head += [f"{VARIANT_LABELS[v]} (L/min)" for v in abl]
    if PARAMS in variants:
        head += ["--params model (L/min)", "--params error (%)"]
    rows = []
    for s in sr.steps:
        c, m = s.point.conditions, s.point.measured
        r = [
            str(s.point.index),
            _f(c.frequency_hz, "g"),
            _f(c.vpp_v, "g"),
            _f(c.bias_v, "g"),
            _f(c.accumulator_pa / 1e6, "g"),
            _f(c.load_kg, "g"),
            _f(m.get("flow_lpm"), ".4f") + _pm(m, "flow_lpm"),
            _f(m.get("flow_meter_lpm"), ".4f") + _pm(m, "flow_meter_lpm"),
            _f(m.get("flow_model_lpm"), ".4f"),
            _f(s.flows_lpm.get(FULL), ".4f")
            + ("" if s.steady.get(FULL, True) else " (not steady)"),
            _f(s.error_pct(FULL), "+.2f"),
            _f(m.get("flow_En"), "+.2f"),
            _contributors(m),
        ]
        r += [_f(s.flows_lpm.get(v), ".4f") for v in abl]
        if PARAMS in variants:
            r += [_f(s.flows_lpm.get(PARAMS), ".4f"), _f(s.error_pct(PARAMS), "+.2f")]
        rows.append(r)
    return _table(head, rows)


def _pm(m: dict, name: str) -> str:
    """' ± U' (k = 2) where the summary has the result's X_U (issue 28)."""
    u = m.get(f"{name}_U")
    return f" ± {u:.4f}" if isinstance(u, float) and math.isfinite(u) else ""


def _contributors(m: dict) -> str:
    """The displacement flow's budget, its two largest shares of u^2 (rig.run.result_u)."""
    from rig.run.result_u import flow_shares

    top = flow_shares(m.get("flow_lpm", math.nan), m.get("flow_lpm_U", math.nan))[:2]
    return ", ".join(f"{k} {v:.0f} %" for k, v in top) or "n/a"


def _stats_cells(st: Stats) -> list[str]:
    return [
        _f(st.bias, ".4g"),
        _f(st.rmse, ".4g"),
        _f(st.nrmse_pct, ".3g"),
        _f(st.r2, ".4f"),
        str(st.n),
    ]


def _residuals_html(sr: SessionReport) -> str:
    head = ["channel", "unit", "bias", "RMSE", "NRMSE (% of range)", "R²", "samples"]
    rows = [[_e(ch), _e(st.units)] + _stats_cells(st) for ch, st in sr.overall.items()]
    out = "<h4>Overall (pooled over every completed step)</h4>" + _table(head, rows, left=2)
    rows = []
    for s in sr.steps:
        for ch, st in s.residuals.items():
            rows.append([str(s.point.index), _e(ch), _e(st.units)] + _stats_cells(st))
    out += (
        "<details><summary>Per step and channel</summary>"
        + _table(["step"] + head, rows, left=3)
        + "</details>"
    )
    return out


def _variants_html(sr: SessionReport, variants: Sequence[str]) -> str:
    rows = []
    for v in variants:
        d = variant_summary(sr.steps, v)
        rows.append(
            [
                _e(d["label"]),
                _f(d["flow_error_rms_pct"], ".3g"),
                _f(d["flow_error_mean_abs_pct"], ".3g"),
                _f(d["flow_error_rms_lpm"], ".4f"),
                str(d["steps_with_error"]),
            ]
        )
    return _table(
        ["model", "RMS flow error (%)", "mean |error| (%)", "RMS error (L/min)", "steps"],
        rows,
        left=1,
    )


def _head_html(rep: Report) -> list[str]:
    parts = [
        f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8>"
        f"<title>MEHA validation report</title><style>{CSS}</style></head><body>"
    ]
    names = ", ".join(s.provenance.name for s in rep.sessions)
    parts.append(
        f"<h1>MEHA validation report</h1><p>{_e(names)}</p>"
        f"<p class=note>Generated {_e(rep.generated_utc)} by meha-rig "
        f"{_e(rep.package_version)} (commit {_e(rep.git_commit or '–')}); "
        f"{rep.model_runs} model runs on {_e(rep.executor)} in "
        f"{_f(rep.model_wall_s, '.1f')} s"
        + (
            f" ({rep.model_runs_cached} from the model-run cache)."
            if rep.model_runs_cached
            else "."
        )
        + (
            f" --params {_e(rep.params_file)} (SHA-256 <code>{_e(rep.params_sha256)}</code>)."
            if rep.params_file
            else ""
        )
        + "</p>"
    )
    # provenance, side by side
    parts.append("<h2>Sessions</h2><div class=side>")
    for sr in rep.sessions:
        parts.append(
            f"<div><h3>{_e(sr.provenance.name)}</h3>{_provenance_html(sr.provenance)}"
            + "".join(f"<p class=note>{_e(n)}</p>" for n in sr.notes)
            + "</div>"
        )
    parts.append("</div>")
    return parts


def _sweeps_html(rep: Report, multi: bool, batch: FigureBatch) -> list[str]:
    """The sweep curves, one figure per swept axis across sessions (and their errors)."""
    parts = [
        "<h2>Flow: measured against model</h2>"
        "<p class=note>Markers: measured flow (from the displacement, the session "
        "summary's flow_lpm); lines: the offline model's operating point at the step's "
        "setpoints. One curve per group of the other setpoints"
        + (" and per session" if multi else "")
        + ".</p>"
    ]
    axes = sorted({sr.axis for sr in rep.sessions}, key=SETPOINTS.index)
    for axis in axes:
        ss = [sr for sr in rep.sessions if sr.axis == axis]
        figs = AXIS_FIGS.get(axis, "")
        parts.append(
            _img(
                batch.add(fig_sweep, ss, axis, rep.variants, multi),
                f"Flow rate against {AXIS_LABELS[axis].split(' (')[0].lower()}"
                + (f", as in the paper's {figs}" if figs else ""),
                f"sweep {axis}",
            )
        )
        parts.append(
            _img(
                batch.add(fig_error, ss, axis, rep.variants, multi),
                "Flow rate error 100 (measured − model)/model against the swept "
                "variable, as in the paper's Fig 9",
                f"error {axis}",
            )
        )
    return parts


def _session_html(sr: SessionReport, variants: Sequence[str], batch: FigureBatch) -> list[str]:
    """One session: its steps, model variants, residual statistics and waveforms."""
    name = _e(sr.provenance.name)
    parts = [f"<h2>{name}: steps</h2>" + _steps_html(sr, variants)]
    if len(variants) > 1:
        parts.append(f"<h3>{name}: model variants (Figs 8–9)</h3>" + _variants_html(sr, variants))
        parts.append(
            _img(
                batch.add(fig_ablation, sr, variants, error=False),
                "Flow rate: measured and every model variant (Fig 8)",
                f"ablation flow {sr.provenance.name}",
            )
        )
        parts.append(
            _img(
                batch.add(fig_ablation, sr, variants, error=True),
                "Flow rate error of every model variant (Fig 9)",
                f"ablation error {sr.provenance.name}",
            )
        )
    parts.append(
        f"<h3>{name}: residual statistics</h3><p class=note>Source: "
        f"{_e(sr.residual_source)}. Residual = measured − model over the whole pump "
        f"cycles of each step's measure window; NRMSE = RMSE / (max − min of the "
        f"measured values); R² = 1 − mean(r²)/var(measured); x_L relative to its "
        f"first sample. SI units.</p>" + _residuals_html(sr)
    )
    parts.append(f"<h3>{name}: waveforms</h3>")
    by_index = {s.point.index: s for s in sr.steps}
    for w in sr.waveforms:
        c = by_index[w.index].point.conditions
        cap = (
            f"Step {w.index}: {c.frequency_hz:g} Hz, {c.vpp_v:g} Vpp / {c.bias_v:g} V, "
            f"{c.accumulator_pa / 1e6:g} MPa, {c.load_kg:g} kg. Model: {_e(w.note)}."
        )
        parts.append(
            _img(
                w.png if w.png is not None else batch.add(fig_waveform, w, c.frequency_hz),
                cap,
                f"waveform {sr.provenance.name} step {w.index}",
            )
        )
    return parts


def report_html(rep: Report) -> str:
    """The report as one self-contained HTML page (figures inline, no external URL)."""
    multi = len(rep.sessions) > 1
    batch = FigureBatch()
    parts = _head_html(rep) + _sweeps_html(rep, multi, batch)
    # per session: tables, ablations, residuals, waveforms
    for sr in rep.sessions:
        parts += _session_html(sr, rep.variants, batch)
    parts.append(LOAD_SCRIPT + "</body></html>")
    return batch.fill("\n".join(parts))


def _criterion_label(criterion: str | None) -> str:
    """What judged the steps against the twin (rig.run.verdict; docs/uncertainty.md)."""
    if criterion == "en":
        return "on E_n: |E_n| ≤ 1 agrees (the flow band only for a step without an E_n)"
    return "on the flow band (residuals.verdict.flow_error_pct)" + (
        "" if criterion == "band" else "; the session does not record it (before the choice)"
    )


def _clock_label(pv: Provenance) -> str:
    """The run's clock: a paced run is no fast one (sessions before `clock`: virtual or not)."""
    if pv.clock is not None:
        return {"paced": "paced clock", "fast": "--fast clock", "wall": "wall clock"}.get(
            pv.clock, pv.clock
        )
    return "virtual clock" if pv.fast else "wall clock"
