"""rig/run/overrange.py: a pressure reported out of its transmitter's range trips at that sample
(over range: over-pressure; under range: sensor fault), with the reading and the range in the
message; a sample flagged faulty stays invalid (the silence check's)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.bench.rigfile import RigFileError, builtin_path, load_rig
from drivers.core.blocks import Block
from rig.run.acquisition import Channel
from rig.protocol.limits import LimitsInForce
from rig.run.overrange import earliest, range_trip
from rig.run.safety import classify, over_limit

LIM = LimitsInForce(
    max_pressure_pa=4e6,
    max_coil_current_a=5.0,
    max_vpp_v=8.0,
    min_frequency_hz=1.0,
    max_frequency_hz=450.0,
    max_load_kg=18.0,
    sensor_timeout_s=0.5,
    source={"max_pressure_pa": "protocol"},
)
CONFIG = load_rig(None)[0]  # the built-in rig: range_mpa [-0.1, 10] on every pressure


def channels():
    made: dict[str, Channel] = {}

    def get(name: str, units: str) -> Channel:
        if name not in made:
            made[name] = Channel(name, units, 0.0)
            classify(made[name], LIM)
        return made[name]

    return get


T = np.arange(10) * 1e-3 + 1.0  # rig time of ten SYNCs


def block(ch: str, flags: dict[int, tuple[int, float]], units: str = "Pa") -> Block:
    """Ten samples at 1 MPa, sample k out of range (sign, reading) for k in flags."""
    v = np.full(10, 1e6)
    ok = np.ones(10, bool)
    oor = np.zeros(10, np.int8)
    rep = np.full(10, np.nan)
    for k, (sign, x) in flags.items():
        v[k], ok[k], oor[k], rep[k] = np.nan, False, sign, x
    return Block(ch, T, v, ok, units, oor if flags else None, rep if flags else None)


def test_over_range_is_over_pressure_at_that_sample_with_reading_and_range():
    trip = range_trip([block("p_h", {3: (+1, 10.2e6), 5: (+1, 10.3e6)})], channels(), LIM, CONFIG)
    assert trip is not None and trip.kind == "over-pressure" and trip.channel == "p_h"
    assert trip.t_s == T[3] and trip.value == 10.2e6 and trip.limit == 4e6
    assert str(trip) == (
        "over-pressure: p_h: 10.2 MPa reported over range (sensor range -0.1..10 MPa; "
        "max_pressure 4 MPa (protocol)) at t = 1.0030 s"
    )
    # the plain limit check sees nothing in it: the sample is not valid (the old 'no reading')
    assert over_limit([block("p_h", {3: (+1, 10.2e6)})], channels(), LIM) is None


def test_over_range_without_a_reading_or_a_rig_file_range():
    cfg = CONFIG.model_copy(update={"channels": {}})
    trip = range_trip([block("p_ch", {0: (+1, math.nan)})], channels(), LIM, cfg)
    assert trip is not None and trip.kind == "over-pressure" and trip.value == math.inf
    assert "p_ch: beyond range reported over range (sensor range not in the rig file;" in str(trip)


def test_under_range_is_a_sensor_fault_at_that_sample():
    trip = range_trip([block("p_l", {7: (-1, -0.15e6)})], channels(), LIM, CONFIG)
    assert trip is not None and trip.kind == "sensor fault" and trip.t_s == T[7]
    assert str(trip).startswith(
        "sensor fault: p_l: -0.15 MPa reported under range (sensor range -0.1..10 MPa): "
    )


def test_the_earliest_sample_wins_across_channels_and_checks():
    get = channels()
    blocks = [block("p_h", {6: (+1, 11e6)}), block("p_acc", {2: (-1, -0.2e6)})]
    trip = range_trip(blocks, get, LIM, CONFIG)
    assert trip is not None and trip.channel == "p_acc" and trip.t_s == T[2]
    spike = block("p_ch", {})
    spike.value[1] = 4.5e6
    first = earliest(over_limit([spike], get, LIM), trip)
    assert first is not None and first.channel == "p_ch" and first.t_s == T[1]
    assert earliest(None, None) is None


def test_no_out_of_range_samples_or_no_pressure_channel_no_trip():
    get = channels()
    assert range_trip([block("p_h", {})], get, LIM, CONFIG) is None
    # x_L has no pressure limit: a mark there (no product sets one) is not an over-pressure
    assert range_trip([block("x_L", {1: (+1, 1.0)}, units="m")], get, LIM, CONFIG) is None


def test_block_concat_keeps_the_marks_and_checks_their_shape():
    b = Block.concat([block("p_h", {}), block("p_h", {4: (+1, 12e6)})])
    assert b.out_of_range is not None and b.reported is not None
    assert list(np.flatnonzero(b.out_of_range)) == [14] and b.reported[14] == 12e6
    assert np.isnan(b.reported[:14]).all()
    assert Block.concat([block("p_h", {}), block("p_h", {})]).out_of_range is None
    with pytest.raises(ValueError, match="go together"):
        Block("p_h", T, T, T > 0, "Pa", np.zeros(10, np.int8), None)
    with pytest.raises(ValueError, match="must match t_s"):
        Block("p_h", T, T, T > 0, "Pa", np.zeros(3, np.int8), np.zeros(3))


@pytest.mark.parametrize(
    "opts, words",
    [
        ({"range_mpa": [10, 1]}, ["range_mpa", "low < high"]),
        ({"range_mpa": [-0.5, 10]}, ["range_mpa", "-0.1"]),
    ],
)
def test_bad_ranges_are_refused_naming_the_field(tmp_path, opts, words):
    text = (
        builtin_path()
        .read_text()
        .replace("  p_l: {range_mpa: [-0.1, 10]}", f"  p_l: {{range_mpa: {opts['range_mpa']}}}")
    )
    f = tmp_path / "rig.yaml"
    f.write_text(text)
    with pytest.raises(RigFileError) as e:
        load_rig(f)
    msg = str(e.value)
    assert str(f) in msg and "channels.p_l" in msg
    for w in words:
        assert w in msg


def test_a_range_on_a_channel_that_is_no_pressure_is_refused(tmp_path):
    text = (
        builtin_path()
        .read_text()
        .replace(
            "  p_l: {range_mpa: [-0.1, 10]}",
            "  p_l: {range_mpa: [-0.1, 10]}\n  x_L: {range_mpa: [0, 1]}",
        )
    )
    f = tmp_path / "rig.yaml"
    f.write_text(text)
    with pytest.raises(RigFileError, match="x_L.range_mpa: only a pressure channel"):
        load_rig(f)
    assert CONFIG.range_pa_of("p_h") == (-0.1e6, 10e6) and CONFIG.range_pa_of("x_L") is None
