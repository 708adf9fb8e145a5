"""The rig file's reading (drivers/bench/rigfile.py, through model/yamlsafe.py): bad input is one
RigFileError naming the file, the line and the field; NaN and inf are refused wherever a number
goes, except `generator.load_ohm: .inf`, which the product's documentation uses."""

from __future__ import annotations

import math
import os

import pytest

from drivers.bench.rigfile import RigFileError, builtin_path, load_rig

BUILTIN = builtin_path().read_text()


def refused(tmp_path, text: str | bytes) -> tuple[str, str]:
    f = tmp_path / "rig.yaml"
    if isinstance(text, bytes):
        f.write_bytes(text)
    else:
        f.write_text(text)
    with pytest.raises(RigFileError) as e:
        load_rig(f)
    return str(e.value), str(f)


def edit(old: str, new: str) -> str:
    assert old in BUILTIN, old
    return BUILTIN.replace(old, new, 1)


def line(text: str, needle: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), 1) if needle in ln)


@pytest.mark.parametrize(
    "old, new, field",
    [
        ("max_vpp_v: 10.0", "max_vpp_v: .nan", "limits.max_vpp_v"),
        ("max_load_kg: 25", "max_load_kg: .inf", "limits.max_load_kg"),
        ("seed: 0", "seed: 1.0e+400", "simulation.seed"),
        ("flow_noise_lpm: 0.005", "flow_noise_lpm: -.inf", "simulation.flow_noise_lpm"),
        ("max_output_v: 10}", "max_output_v: .inf}", "generator.max_output_v"),
        (
            "max_output_v: 10}",
            "max_output_v: 10, load_ohm: .nan}",
            "generator.load_ohm",
        ),  # inf only
    ],
)
def test_non_finite_numbers_refused(tmp_path, old, new, field):
    text = edit(old, new)
    msg, f = refused(tmp_path, text)
    assert msg.startswith(f"{f}:{line(text, new)}: field '{field}': ")
    assert "not a finite number" in msg


@pytest.mark.parametrize("value", ['"nan"', '"inf"', '"1e400"', "1e400"])
def test_numbers_as_text_refused_too(tmp_path, value):
    """A lax float field converts text: NaN, inf and an overflow are refused there as well."""
    msg, f = refused(tmp_path, edit("max_vpp_v: 10.0", f"max_vpp_v: {value}"))
    assert "field 'limits.max_vpp_v'" in msg and "finite" in msg


def test_load_ohm_may_be_infinite(tmp_path):
    f = tmp_path / "rig.yaml"
    f.write_text(edit("max_output_v: 10}", "max_output_v: 10, load_ohm: .inf}"))
    assert math.isinf(load_rig(f)[0].generator.load_ohm)
    f.write_text(edit("max_output_v: 10}", "max_output_v: 10, load_ohm: 50}"))
    assert load_rig(f)[0].generator.load_ohm == 50


def test_billion_laughs_refused_at_its_anchor(tmp_path):
    text = BUILTIN + '\nbomb: &a ["lol", "lol"]\nmore: [*a, *a, *a]\n'
    msg, f = refused(tmp_path, text)
    assert msg.startswith(f"{f}:{line(text, 'bomb: &a')}: field 'bomb': YAML anchor &a")


@pytest.mark.parametrize("depth", [33, 5000])
def test_deep_nesting_refused(tmp_path, depth):
    text = BUILTIN + "\nextra: " + "[" * depth + "]" * depth + "\n"
    msg, f = refused(tmp_path, text)
    assert msg.startswith(f"{f}:{line(text, 'extra:')}: field 'extra") and "at most 32" in msg


def test_random_bytes_refused(tmp_path):
    msg, f = refused(tmp_path, b"\xfe" + os.urandom(8192))
    assert msg.startswith(f"{f}:1: ") and "not UTF-8" in msg


def test_binary_content_refused(tmp_path):
    text = edit("name: simulated MEHA rig", "name: simulated\x00MEHA rig")
    msg, f = refused(tmp_path, text)
    assert msg.startswith(f"{f}:{line(text, 'name: simulated')}: ") and "binary content" in msg


def test_duplicate_key_refused(tmp_path):
    text = edit("  max_vpp_v: 10.0\n", "  max_vpp_v: 10.0\n  max_vpp_v: 40.0\n")
    msg, f = refused(tmp_path, text)
    assert msg.startswith(f"{f}:{line(text, 'max_vpp_v: 40.0')}: field 'limits.max_vpp_v': ")
    assert "twice" in msg


def test_the_builtin_rig_reads(tmp_path):
    config, text, path = load_rig(None)
    assert config.simulated and text == BUILTIN and path == builtin_path()


def test_interlock_reading_is_a_rig_file_setting(tmp_path):
    """amplifier.interlock_on_means: the driver's reading of 0x56 = 1 [A] by default, the other
    one on request; anything else names the file, the line, the key and the values allowed."""
    f = tmp_path / "rig.yaml"
    assert load_rig(builtin_path())[0].amplifier.interlock_on_means == "loop_open"
    f.write_text(edit("gain: 1.0}", "gain: 1.0, interlock_on_means: loop_closed}"))
    assert load_rig(f)[0].amplifier.interlock_on_means == "loop_closed"
    text = edit("gain: 1.0}", "gain: 1.0, interlock_on_means: closed}")
    msg, path = refused(tmp_path, text)
    assert msg.startswith(f"{path}:{line(text, 'interlock_on_means')}: ")
    assert "field 'amplifier.interlock_on_means'" in msg
    assert "'loop_open'" in msg and "'loop_closed'" in msg


def test_sync_echo_auto_by_interface_and_second_bus_on_pcan_refused(tmp_path):
    """can.sync_echo: auto (the default) resolves per interface (drivers/canopen/echo.py); a
    second bus on a PCAN channel (PCAN-Basic opens a channel once) is refused at reading, with
    the file, the line, the key, why and what to use."""
    from drivers.bench.rigfile_can import CanBus

    assert load_rig(builtin_path())[0].can.resolved_echo() == "second_bus"  # socketcand
    assert CanBus(interface="pcan", channel="PCAN_USBBUS1").resolved_echo() == "own"
    assert CanBus(interface="socketcan").resolved_echo() == "second_bus"
    assert CanBus(interface="pcan", sync_echo="own").resolved_echo() == "own"
    pcan = "interface: pcan, channel: PCAN_USBBUS1"
    text = edit("interface: socketcand, channel: meha, host: 127.0.0.1", pcan).replace(
        "simulated: true", "simulated: false"
    )
    f = tmp_path / "ok.yaml"
    f.write_text(text.replace("port: sim", "port: /dev/null"))
    assert load_rig(f)[0].can.resolved_echo() == "own"
    bad = text.replace(pcan, pcan + ", sync_echo: second_bus")
    msg, path = refused(tmp_path, bad)
    assert msg.startswith(f"{path}:{line(bad, 'sync_echo')}: field 'can.sync_echo': ")
    assert "PCAN-Basic opens a channel once" in msg and "use sync_echo: own" in msg
    own = edit("host: 127.0.0.1,", "host: 127.0.0.1, sync_echo: own,")
    msg, _ = refused(tmp_path, own)
    assert "field 'can.sync_echo'" in msg and "use sync_echo: second_bus" in msg


def test_heartbeat_consumer_time_default_and_range(tmp_path):
    config, _, _ = load_rig(None)
    assert config.can.heartbeat_consumer_ms is None
    assert config.can.consumer_time_s() == pytest.approx(0.3)  # 3 x heartbeat_ms 100
    f = tmp_path / "rig.yaml"
    f.write_text(edit("heartbeat_ms: 100}", "heartbeat_ms: 100, heartbeat_consumer_ms: 750}"))
    assert load_rig(f)[0].can.consumer_time_s() == pytest.approx(0.75)
    for bad in (100, 70_000):  # not above the producer time; past 0x1016's 16 bits
        text = edit("heartbeat_ms: 100}", f"heartbeat_ms: 100, heartbeat_consumer_ms: {bad}}}")
        msg, name = refused(tmp_path, text)
        assert msg.startswith(f"{name}:{line(text, 'heartbeat_consumer_ms')}: field 'can")
        assert "heartbeat_consumer_ms" in msg or "65535" in msg, msg


def test_checks_section_reads_a_bare_off_and_refuses_what_cannot_be(tmp_path):
    """checks.<name>: YAML 1.1 reads `off` as false (meant: off); a rest check has no
    each_step; an unknown check is named."""
    from drivers.bench.rigfile import RigFileError, builtin_path, load_rig

    base = builtin_path().read_text()
    f = tmp_path / "rig.yaml"
    f.write_text(base + "checks:\n  current: {commissioning: off, each_step: off}\n")
    c = load_rig(f)[0].check_of("current")
    assert (c.commissioning, c.each_step) == ("off", "off")
    assert load_rig(f)[0].check_of("flow").each_step == "trip"  # the default
    for text, words in (
        ("checks:\n  rest_pressure: {each_step: warn}\n", "runs before the first step only"),
        ("checks:\n  bogus: {commissioning: warn}\n", "checks.bogus"),
    ):
        f.write_text(base + text)
        with pytest.raises(RigFileError, match=words):
            load_rig(f)
