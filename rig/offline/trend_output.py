"""`rig trend`'s output: the trend as JSON (the baseline in it can be given back with
`--baseline FILE`), as CSV (one row per session) and as one HTML page with an SVG plot per
parameter (the band and every session's value).
"""

from __future__ import annotations

import csv
import html
import io
import math
from pathlib import Path
from typing import TYPE_CHECKING

from rig.offline.trend_band import FLAG_SIGMA, baseline_to_json

if TYPE_CHECKING:
    from rig.offline.trend import TrendResult


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def to_json(res: TrendResult) -> dict:
    rows = []
    for k, f in enumerate(res.fits):
        params: dict[str, dict[str, object]] = {}
        row: dict[str, object] = {
            "session": Path(f.record.path).name,
            "path": f.record.path,
            "started": f.record.started.isoformat(),
            "protocol": f.record.protocol,
            "status": f.record.status,
            "converged": f.converged,
            "rms_flow_residual_lpm": _num(f.rms_after_lpm),
            "model_evaluations": f.model_evaluations,
            "parameters": params,
        }
        for p in (p for p in res.points if p.session == k):
            params[p.name] = {
                "value": p.value,
                "std_error": _num(p.std_error),
                "z": _num(p.z),
                "flagged": p.flagged,
                "unit": f.units[p.name],
            }
        row["flagged"] = any(bool(v["flagged"]) for v in params.values())
        a = next((a for a in res.attributions if a.session == k), None)
        if a is not None:
            row["attribution"] = {
                "most_likely": a.best.name if a.best else None,
                "part": a.best.part if a.best else None,
                "signature_sigma": _num(a.signature_norm),
                "ranking": [
                    {
                        "parameter": c.name,
                        "part": c.part,
                        "explained": c.explained,
                        "implied_change_pct": _num(c.implied_change_pct),
                        "sensitivity_sigma_per_5pct": _num(c.norm),
                        "observable": c.observable,
                    }
                    for c in a.ranking
                ],
                "evidence": list(a.evidence),
            }
        rows.append(row)
    return {
        "parameters": list(res.options.names),
        "flag_sigma": FLAG_SIGMA,
        "baseline": baseline_to_json(res.baseline),
        "sessions": rows,
        "flagged": [Path(res.fits[k].record.path).name for k in res.flagged()],
        "method": (
            "per session: rig fit (least squares of the model flow against the "
            "measured flow per step); band: baseline mean +- 3 sigma_b, sigma_b = "
            "max(sample std of the baseline fits, RMS of their standard errors); "
            "flag: |value - mean| / sqrt(sigma_b^2 + se^2) >= 3; attribution: cos^2 "
            "of the measured feature signature and each candidate's model sensitivity "
            "(docs/trend.md)"
        ),
    }


def to_csv(res: TrendResult) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["session", "started", "protocol", "status"]
    for n in res.options.names:
        u = res.baseline.params[n].unit
        head += [f"{n} [{u}]", f"{n}_std_error [{u}]", f"{n}_z", f"{n}_flagged"]
    head += ["flagged", "most_likely_part", "explained"]
    w.writerow(head)
    for k, f in enumerate(res.fits):
        row: list[object] = [
            Path(f.record.path).name,
            f.record.started.isoformat(),
            f.record.protocol,
            f.record.status,
        ]
        pts = {p.name: p for p in res.points if p.session == k}
        for n in res.options.names:
            p = pts[n]
            row += [repr(p.value), repr(p.std_error), f"{p.z:.3f}", int(p.flagged)]
        a = next((a for a in res.attributions if a.session == k), None)
        best = a.best if a else None
        row += [
            int(any(p.flagged for p in pts.values())),
            best.name if best else "",
            f"{best.explained:.3f}" if best else "",
        ]
        w.writerow(row)
    return buf.getvalue()


def _svg_plot(res: TrendResult, name: str) -> str:
    W, H, L, R, T, B = 720, 260, 80, 20, 20, 50
    band = res.baseline.params[name]
    ts = [f.record.started.timestamp() for f in res.fits]
    t0 = ts[0]
    xs = [t - t0 for t in ts]
    pts = [p for p in res.points if p.name == name]
    ys = [p.value for p in pts]
    es = [p.std_error if math.isfinite(p.std_error) else 0.0 for p in pts]
    lo = min([y - e for y, e in zip(ys, es)] + [band.mean - 3.5 * band.sigma])
    hi = max([y + e for y, e in zip(ys, es)] + [band.mean + 3.5 * band.sigma])
    if hi <= lo:
        hi, lo = lo + 1, lo - 1
    xr = (max(xs) - min(xs)) or 1.0
    X = lambda x: L + (W - L - R) * (x - min(xs)) / xr  # noqa: E731
    Y = lambda y: T + (H - T - B) * (hi - y) / (hi - lo)  # noqa: E731
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
        f'viewBox="0 0 {W} {H}" role="img" aria-label="{html.escape(name)} against session time">'
    ]
    out.append(
        f'<rect x="{L}" y="{Y(band.mean + 3 * band.sigma):.1f}" width="{W - L - R}" '
        f'height="{Y(band.mean - 3 * band.sigma) - Y(band.mean + 3 * band.sigma):.1f}" '
        f'fill="#cfe8cf"><title>baseline band: mean +- 3 sigma</title></rect>'
    )
    out.append(
        f'<line x1="{L}" x2="{W - R}" y1="{Y(band.mean):.1f}" y2="{Y(band.mean):.1f}" '
        f'stroke="#4a4" stroke-dasharray="4 3"/>'
    )
    out.append(
        f'<line x1="{L}" x2="{L}" y1="{T}" y2="{H - B}" stroke="#333"/>'
        f'<line x1="{L}" x2="{W - R}" y1="{H - B}" y2="{H - B}" stroke="#333"/>'
    )
    for y in (lo, band.mean, hi):
        out.append(
            f'<text x="{L - 6}" y="{Y(y) + 4:.1f}" text-anchor="end" font-size="11">{y:.5g}</text>'
        )
    for x, y, e, p, f in zip(xs, ys, es, pts, res.fits):
        c = "#c00" if p.flagged else "#036"
        out.append(
            f'<line x1="{X(x):.1f}" x2="{X(x):.1f}" y1="{Y(y - e):.1f}" y2="{Y(y + e):.1f}" '
            f'stroke="{c}"/>'
        )
        out.append(
            f'<circle cx="{X(x):.1f}" cy="{Y(y):.1f}" r="{5 if p.flagged else 3.5}" fill="{c}">'
            f"<title>{html.escape(Path(f.record.path).name)}: {y:.6g} +- {e:.2g}, "
            f"z = {p.z:+.1f}{' FLAGGED' if p.flagged else ''}</title></circle>"
        )
    out.append(
        f'<text x="{(L + W - R) / 2}" y="{H - 12}" text-anchor="middle" font-size="12">'
        f"session time, s from {html.escape(res.fits[0].record.started.isoformat())}</text>"
    )
    out.append(
        f'<text x="14" y="{(T + H - B) / 2}" font-size="12" transform="rotate(-90 14 '
        f'{(T + H - B) / 2})" text-anchor="middle">{html.escape(name)} '
        f"[{html.escape(band.unit)}]</text></svg>"
    )
    return "".join(out)


def to_html(res: TrendResult) -> str:
    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>rig trend</title>"
        "<style>body{font-family:sans-serif;margin:2em;max-width:60em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px;"
        "font-size:13px}.flag{color:#c00;font-weight:bold}</style></head><body>",
        f"<h1>Actuator health: {e(', '.join(res.options.names))} across "
        f"{len(res.fits)} sessions</h1>",
        f"<p>Baseline: {e(res.baseline.source)}. Band: mean ± {FLAG_SIGMA:g} σ; a session "
        f"is flagged where |value − mean| / √(σ<sub>b</sub>² + se²) ≥ {FLAG_SIGMA:g}.</p>",
    ]
    for n in res.options.names:
        b = res.baseline.params[n]
        parts.append(
            f"<h2>{e(n)}</h2><p>baseline {b.mean:.6g} {e(b.unit)}, σ<sub>b</sub> "
            f"{b.sigma:.3g} (scatter {b.scatter:.3g}, RMS standard error {b.rms_se:.3g})"
            f"</p>" + _svg_plot(res, n)
        )
    parts.append(
        "<h2>Sessions</h2><table><tr><th>session</th><th>started</th>"
        + "".join(f"<th>{e(n)}</th><th>z</th>" for n in res.options.names)
        + "<th>most likely</th></tr>"
    )
    for k, f in enumerate(res.fits):
        pts = {p.name: p for p in res.points if p.session == k}
        a = next((a for a in res.attributions if a.session == k), None)
        best = a.best if a else None
        cells = "".join(
            f"<td>{pts[n].value:.6g} ± {pts[n].std_error:.2g}</td>"
            f"<td class='{'flag' if pts[n].flagged else ''}'>{pts[n].z:+.1f}</td>"
            for n in res.options.names
        )
        parts.append(
            f"<tr><td>{e(Path(f.record.path).name)}</td><td>{e(f.record.started.isoformat())}"
            f"</td>{cells}<td>{e(best.part + ' (' + best.name + ')') if best else ''}</td></tr>"
        )
    parts.append("</table>")
    for a in res.attributions:
        f = res.fits[a.session]
        parts.append(
            f"<h3>{e(Path(f.record.path).name)}: "
            f"{e(a.best.part + ' (' + a.best.name + ')') if a.best else 'no candidate'}</h3>"
            "<table><tr><th>candidate</th><th>part</th><th>explained</th>"
            "<th>implied change</th><th>σ per 5 %</th></tr>"
        )
        for c in a.ranking:
            parts.append(
                f"<tr><td>{e(c.name)}</td><td>{e(c.part)}</td>"
                f"<td>{100 * c.explained:.0f} %</td><td>{c.implied_change_pct:+.1f} %</td>"
                f"<td>{c.norm:.2g}{'' if c.observable else ' (not observable)'}</td></tr>"
            )
        parts.append("</table><ul>" + "".join(f"<li>{e(x)}</li>" for x in a.evidence) + "</ul>")
    parts.append("</body></html>")
    return "\n".join(parts)
