"""The report's figures (rig/offline/report_render.py): every placeholder gets its own figure, in
order, drawn in this process (never on a forked one: a fork from a process with threads can hang
on a lock another thread held); a figure that fails fails the report; text that looks like a
placeholder is left alone."""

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


def test_every_placeholder_gets_its_figure_in_order_drawn_here():
    batch = RR.FigureBatch()
    page = batch.fill("@@figure-0@@ " + _page(batch, 5))  # a look-alike without the batch's nonce
    head, figures = page.split(" ", 1)
    assert head == "@@figure-0@@"
    got = [f.split(":") for f in figures.split("|")]
    assert [(a, b) for a, b, _ in got] == [(f"f{k}", f"{k / 2:g}") for k in range(5)]
    assert {int(p) for _, _, p in got} == {os.getpid()}  # drawn here, no process forked


def test_a_failing_figure_fails_the_page():
    batch = RR.FigureBatch()
    page = batch.add(_fig, "a") + batch.add(_broken, "b")
    with pytest.raises(ValueError, match="no figure b"):
        batch.fill(page)
