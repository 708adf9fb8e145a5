"""The report's figures drawn side by side (rig/offline/report_render.py): every placeholder gets its
own figure, in order, drawn on forked processes with more than one worker and here with one; a
figure that fails fails the report; text that looks like a placeholder is left alone."""

from __future__ import annotations

import os

import pytest

from rig.offline import report_render as RR


def _fig(label: str, scale: float = 1.0) -> str:
    return f"{label}:{scale:g}:{os.getpid()}"


def _broken(label: str) -> str:
    raise ValueError(f"no figure {label}")


def _page(batch: RR.FigureBatch, n: int) -> str:
    return "|".join(batch.add(_fig, f"f{k}", scale=k / 2) for k in range(n))


@pytest.mark.parametrize("workers", [1, 2])
def test_every_placeholder_gets_its_figure_in_order(workers):
    batch = RR.FigureBatch(workers)
    page = batch.fill("@@figure-0@@ " + _page(batch, 5))  # a look-alike without the batch's nonce
    head, figures = page.split(" ", 1)
    assert head == "@@figure-0@@"
    got = [f.split(":") for f in figures.split("|")]
    assert [(a, b) for a, b, _ in got] == [(f"f{k}", f"{k / 2:g}") for k in range(5)]
    pids = {int(p) for _, _, p in got}
    if workers == 1:
        assert pids == {os.getpid()}  # drawn here
    else:
        assert os.getpid() not in pids  # drawn on the forked workers
    assert RR._CALLS == ()  # nothing left behind for the next batch


def test_a_failing_figure_fails_the_page():
    batch = RR.FigureBatch(2)
    page = batch.add(_fig, "a") + batch.add(_broken, "b")
    with pytest.raises(ValueError, match="no figure b"):
        batch.fill(page)
    assert RR._CALLS == ()


def test_real_figures_are_the_same_drawn_anywhere():
    """A waveform-free figure of the report drawn here and on a worker: the same PNG bytes."""
    import math

    from rig.offline.report_figures import _plt, _png

    def curve(n: int) -> str:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(3, 2))
        ax.plot([math.sin(k / 3) for k in range(n)])
        fig.tight_layout()
        return _png(fig)

    here = RR.render_all([(curve, (40,), {}), (curve, (50,), {})], workers=1)
    there = RR.render_all([(curve, (40,), {}), (curve, (50,), {})], workers=2)
    assert here == there and here[0] != here[1]
