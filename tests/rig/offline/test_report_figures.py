"""The report's figures (rig/offline/report_figures.py): each drawn once, at the resolution it is
saved at."""

from __future__ import annotations

import base64
import io

import numpy as np
from PIL import Image

from rig.offline.report_data import Series, Waveform, Window
from rig.offline.report_figures import DPI, fig_waveform


def _waveform() -> Waveform:
    t = np.linspace(0.0, 0.1, 101)
    meas = {"p_ch": Series(t, 4e5 + 1e5 * np.sin(2 * np.pi * 200 * t)), "x_L": Series(t, 1e-3 * t)}
    model = {ch: Series(s.t, s.v * 1.01) for ch, s in meas.items()}
    return Waveform(0, "live twin", True, "", Window(0.0, 0.1), meas, model)


def test_a_figure_is_drawn_once_at_the_dpi_it_is_saved_at(monkeypatch):
    """tight_layout lays the figure out, then savefig draws it once: no second draw for the
    placeholder layout engine tight_layout leaves behind (matplotlib >= 3.6 draws a figure
    with a layout engine once more before saving it)."""
    from matplotlib.figure import Figure

    draws: list[float] = []
    draw = Figure.draw

    def counted(self, renderer):
        draws.append(self.dpi)
        return draw(self, renderer)

    monkeypatch.setattr(Figure, "draw", counted)
    png = fig_waveform(_waveform(), 200.0)
    assert draws == [DPI]
    img = Image.open(io.BytesIO(base64.b64decode(png)))
    assert img.size == (round(6.4 * DPI), round((1.55 * 2 + 0.5) * DPI))  # two panels
