"""The twin process's messages (rig/live/twin_process.py) without a process: how its blocks are
joined and when they go."""

import queue

import numpy as np

from drivers.core.blocks import Block
from rig.live.twin_process import _send, packed


def blk(ch: str, t0: float, n: int = 3) -> Block:
    t = t0 + 1e-3 * np.arange(n)
    return Block(ch, t, t * 10.0, np.arange(n) % 2 == 0, "Pa")


def test_packed_joins_each_channels_consecutive_pieces_in_order():
    items = [
        ("model", 0, blk("p_h", 0.0)),
        ("residual", 0, blk("p_h", 0.0)),
        ("model", 0, blk("x_L", 0.0)),
        ("model", 0, blk("p_h", 0.003)),  # after the first p_h piece: joined to it
        ("model", 1, blk("p_h", 0.006)),  # another step: its own
        ("model", 0, blk("x_L", 0.001)),  # overlaps the x_L piece before it: its own
        ("residual", 0, blk("p_h", 0.003)),
    ]
    out = packed(items)
    assert [(k, i, b.channel, len(b)) for k, i, b in out] == [
        ("model", 0, "p_h", 6),
        ("residual", 0, "p_h", 6),
        ("model", 0, "x_L", 3),
        ("model", 1, "p_h", 3),
        ("model", 0, "x_L", 3),
    ]
    joined = out[0][2]
    np.testing.assert_array_equal(joined.t_s, np.concatenate([items[0][2].t_s, items[3][2].t_s]))
    np.testing.assert_array_equal(
        joined.value, np.concatenate([items[0][2].value, items[3][2].value])
    )
    np.testing.assert_array_equal(
        joined.valid, np.concatenate([items[0][2].valid, items[3][2].valid])
    )
    # every sample is still there, once
    assert sum(len(b) for _, _, b in out) == sum(len(b) for _, _, b in items)


class _Core:
    """What `_send` asks of a TwinCore: its output, the steps given up, a step's result."""

    def __init__(self) -> None:
        self.out: list = []
        self.given_up: list[int] = []
        self.results: dict[int, dict] = {}

    def take_output(self) -> list:
        out, self.out = self.out, []
        return out

    def take_given_up(self) -> list[int]:
        out, self.given_up = self.given_up, []
        return out

    def finish_step(self, i: int) -> dict | None:
        return self.results.pop(i, None)


def _sent(q: queue.Queue) -> list:
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


def test_blocks_are_held_while_busy_and_always_go_before_their_steps_result():
    core, q, finishing = _Core(), queue.Queue(), {0}
    core.out = [("model", 0, blk("p_h", 0.0))]
    assert not _send(core, q, finishing, flush=False)  # busy: held
    assert _sent(q) == []
    core.out.append(("model", 0, blk("p_h", 0.003)))
    core.results[0] = {"model_complete": True}
    assert _send(core, q, finishing, flush=False)  # a result: its blocks first, in one message
    got = _sent(q)
    assert [m[0] for m in got] == ["blocks", "result"]
    assert [(k, i, len(b)) for k, i, b in got[0][2]] == [("model", 0, 6)]
    assert finishing == set()
    core.out = [("residual", 1, blk("x_L", 1.0))]
    assert _send(core, q, finishing, flush=True)  # caught up: they go
    assert [m[0] for m in _sent(q)] == ["blocks"]
    assert _send(core, q, finishing, flush=True) and _sent(q) == []  # nothing: no message
