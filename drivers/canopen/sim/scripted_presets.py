"""The scripted SDO peer's product presets: each sensor's objects as its manual lists them
(INSTRUMENTS.md §4, §5)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

from drivers.canopen.sim.scripted import (
    BAR,
    PDO_NOT_VALID,
    RTR_NOT_ALLOWED,
    MockNode,
    Obj,
    boolean,
    f32,
    i16,
    i32,
    string,
    u8,
    u16,
    u32,
)


# ============================================================================ product presets
def communication(
    node_id: int,
    *,
    device_type: int,
    vendor: int = 0,
    product: int = 0,
    revision: int = 0,
    serial: int = 0,
    name: str | None = None,
    heartbeat_ms: int = 0,
    sync_counter: int | None = 0,
    sync_window: bool = False,
) -> dict[tuple[int, int], Obj]:
    """The CiA 301 objects every preset has (§0). ``sync_counter=None``: node without 0x1019."""
    objs: dict[tuple[int, int], Obj] = {
        (0x1000, 0): u32(device_type, "ro"),
        (0x1001, 0): u8(0, "ro"),
        (0x1005, 0): u32(0x80),
        (0x1014, 0): u32(0x80 + node_id),
        (0x1017, 0): u16(heartbeat_ms),
        (0x1018, 0): u8(4, "ro"),
        (0x1018, 1): u32(vendor, "ro"),
        (0x1018, 2): u32(product, "ro"),
        (0x1018, 3): u32(revision, "ro"),
        (0x1018, 4): u32(serial, "ro"),
    }
    if name is not None:
        objs[(0x1008, 0)] = string(name)
    if sync_counter is not None:
        objs[(0x1019, 0)] = u8(sync_counter)
    if sync_window:
        objs[(0x1007, 0)] = u32(0)
    return objs


def tpdo(
    n: int,
    cob_id: int,
    trans_type: int,
    mapping: Iterable[int],
    *,
    event_timer: int = 0,
    inhibit: int = 0,
    entries: int = 8,
    sync_start: bool = False,
) -> dict[tuple[int, int], Obj]:
    """TPDO n: communication record 0x18xx and mapping 0x1Axx with ``entries`` mapping slots."""
    com, mp = 0x1800 + n - 1, 0x1A00 + n - 1
    mapping = list(mapping)
    objs = {
        (com, 0): u8(6 if sync_start else 5, "ro"),
        (com, 1): u32(cob_id),
        (com, 2): u8(trans_type),
        (com, 3): u16(inhibit),
        (com, 5): u16(event_timer),
        (mp, 0): u8(len(mapping)),
    }
    if sync_start:
        objs[(com, 6)] = u8(0)
    for k in range(1, entries + 1):
        objs[(mp, k)] = u32(mapping[k - 1] if k <= len(mapping) else 0)
    return objs


def danfoss_dst_p92c(
    node_id: int,
    *,
    pressure: int = 100000,
    digits: int = 3,
    unit: int = BAR,
    trans_type: int = 254,
    event_timer: int = 100,
) -> MockNode:
    """Danfoss DST P92C (§4 [DAN]): TPDO1 0x180+id, DLC 5, 0x1A00:01 = 0x91300120, :02 = 0x61500108,
    :03/:04 = 0; the manual's frame `A0 86 01 00 00` is pressure 100000, status 0.
    [A]: device type 0x00000194 (no additional-info bits), vendor/product ids 0, 0x6131 = bar and
    0x6132 = 3 (the example gives neither), transmission type 254 with a 100 ms event timer,
    only TPDO1 present, 0x1019 present and 0."""
    objs = communication(node_id, device_type=0x00000194, name="DST P92C")
    objs |= tpdo(
        1, 0x180 + node_id, trans_type, [0x91300120, 0x61500108], event_timer=event_timer, entries=4
    )
    objs |= {
        (0x9130, 0): u8(1, "ro"),
        (0x9130, 1): i32(pressure),
        (0x6150, 0): u8(1, "ro"),
        (0x6150, 1): Obj("B", 0, "ro", True),
        (0x6131, 0): u8(1, "ro"),
        (0x6131, 1): u32(unit),
        (0x6132, 0): u8(1, "ro"),
        (0x6132, 1): u8(digits),
        (0x6130, 0): u8(1, "ro"),
        (0x6130, 1): f32(pressure / 10**digits),
    }
    return MockNode(node_id, objs, product="Danfoss DST P92C")


def wika_d20_9(
    node_id: int,
    *,
    pressure: int = 123456,
    digits: int = 3,
    unit: int = BAR,
    trans_type: int = 254,
    event_timer: int = 10,
) -> MockNode:
    """WIKA D-20-9 (§4 [WIKA5], [WIKA7], [WIKA13]): TPDO1 0x180+NID, DLC 4, default mapping
    0x2090:00 INT32 "process value as integer", remappable to 0x6130:01 REAL32 in PRE-OP only
    (else abort 0x08000022); vendor 0x47.
    [A]: device type 0x00000194, product code 0x00000D20, 0x6131 = bar, 0x6132 = 3, and 0x2090
    scaled like 0x9130; transmission type 254 with a 10 ms event timer."""
    objs = communication(
        node_id,
        device_type=0x00000194,
        vendor=0x47,
        product=0xD20,
        revision=0x00010002,
        serial=4711,
        name="WIKA D-20-9",
    )
    objs |= tpdo(1, 0x180 + node_id, trans_type, [0x20900020], event_timer=event_timer, entries=4)
    objs |= {
        (0x2090, 0): i32(pressure),
        (0x6130, 0): u8(1, "ro"),
        (0x6130, 1): f32(pressure / 10**digits),
        (0x6131, 0): u8(1, "ro"),
        (0x6131, 1): u32(unit),
        (0x6132, 0): u8(1, "ro"),
        (0x6132, 1): u8(digits),
    }
    return MockNode(node_id, objs, product="WIKA D-20-9", mapping_preop_only=True)


def jumo_cantrans_p(
    node_id: int = 124, *, pressure: int = 25000, digits: int = 2, unit: int = BAR
) -> MockNode:
    """JUMO CANtrans p (§4 [JUMO17], [JUMO14], [JUMO-DEF]): node-ID 124, TPDO1 0x180+id, 5 bytes,
    FIXED mapping 0x9130 INT32 + 0x6150 status (every mapping write aborts 0x06010002); status b0
    sensor faulty, b1 overrange, b2 underrange; TPDO5 inactive (not modelled).
    [A]: device type 0x00000194, 0x6131 = bar, 0x6132 = 2, transmission type 255 with a 100 ms
    event timer, the mapping entries themselves answering 0x06010002 (read-only)."""
    objs = communication(node_id, device_type=0x00000194, name="JUMO CANtrans p")
    objs |= tpdo(1, 0x180 + node_id, 255, [0x91300120, 0x61500108], event_timer=100, entries=2)
    objs |= {
        (0x9130, 0): u8(1, "ro"),
        (0x9130, 1): i32(pressure),
        (0x6150, 0): u8(1, "ro"),
        (0x6150, 1): Obj("B", 0, "ro", True),
        (0x6131, 0): u8(1, "ro"),
        (0x6131, 1): u32(unit),
        (0x6132, 0): u8(1, "ro"),
        (0x6132, 1): u8(digits),
    }
    return MockNode(node_id, objs, product="JUMO CANtrans p", fixed_mapping=True)


def temposonics_e(
    node_id: int,
    *,
    position: int = 0,
    velocity: int = 0,
    position_step: int = 1000,
    velocity_step: int = 100,
) -> MockNode:
    """Temposonics E-Series CANopen (§5 [TS-E32], [TS-E33], [TS-E36], [TS-E26]): TPDO1 COB-ID
    0x40000180+id, type 254, inhibit 0, event timer 1 ms, mapping 0x60200120 / 0x60300110 /
    0x64000108 (7 bytes); TPDO2–4 disabled (bit 31), magnets 2–4; 0x6005:01 position step in
    0.001 µm, :02 velocity step in 0.01 mm/s; 0x6503 alarms (bit 0 missing magnet), 0x6504 = 1;
    0x6200 cyclic timer 1 ms; heartbeat 0x1017 = 0.
    [A]: device type 0x00000196, vendor 0x40 (the T-Series' MTS id, [TS-T38]), step values
    1000 (1 µm) and 100 (1 mm/s), magnets 2–4 mapped as 0x6020:0n/0x6030:0n/0x6400:0n."""
    objs = communication(
        node_id,
        device_type=0x00000196,
        vendor=0x40,
        product=0x45,
        name="Temposonics E-Series CANopen",
    )
    objs |= tpdo(1, 0x40000180 + node_id, 254, [0x60200120, 0x60300110, 0x64000108], event_timer=1)
    for m in (2, 3, 4):
        objs |= tpdo(
            m,
            PDO_NOT_VALID | RTR_NOT_ALLOWED | (0x80 + m * 0x100 + node_id),
            254,
            [0x60200020 | m << 8, 0x60300010 | m << 8, 0x64000008 | m << 8],
            event_timer=1,
        )
    objs |= {(0x6020, 0): u8(4, "ro"), (0x6030, 0): u8(4, "ro"), (0x6400, 0): u8(4, "ro")}
    for m in (1, 2, 3, 4):
        objs[(0x6020, m)] = i32(position if m == 1 else 0)
        objs[(0x6030, m)] = i16(velocity if m == 1 else 0)
        objs[(0x6400, m)] = Obj("B", 0, "ro", True)
    objs |= {
        (0x6005, 0): u8(2, "ro"),
        (0x6005, 1): u32(position_step),
        (0x6005, 2): u32(velocity_step),
        (0x6200, 0): u16(1),
        (0x6503, 0): u16(0, "ro"),
        (0x6504, 0): u16(1, "ro"),
    }
    return MockNode(node_id, objs, product="Temposonics E")


def esd_cbx_ai420(node_id: int, *, counts: tuple[int, int, int, int] = (0, 0, 0, 0)) -> MockNode:
    """esd CAN-CBX-AI420 (§3 [ESD-AI46], [ESD-AI83], [ESD-AI87]): 4 channels as INT32 0x6402;
    TPDO1 unused; TPDO2 = 0x280+id, 8 bytes, ch1–2; TPDO3 = 0x380+id, ch3–4; 0x6421 = 7; 0x6426 = 0.
    [A]: "unused" TPDO1 modelled as COB-ID with bit 31 and no mapping; device type 0x00040191
    (CiA 401 with analog inputs, [I]); TPDO2/3 transmission type 255; 0x6423 FALSE."""
    objs = communication(
        node_id, device_type=0x00040191, vendor=0x17, product=0x23030002, name="CAN-CBX-AI420"
    )
    objs |= tpdo(1, PDO_NOT_VALID | (0x180 + node_id), 255, [])
    objs |= tpdo(2, 0x280 + node_id, 255, [0x64020120, 0x64020220])
    objs |= tpdo(3, 0x380 + node_id, 255, [0x64020320, 0x64020420])
    objs |= {
        (0x6402, 0): u8(4, "ro"),
        (0x6421, 0): u8(4, "ro"),
        (0x6423, 0): boolean(False),
        (0x6426, 0): u8(4, "ro"),
    }
    for ch in (1, 2, 3, 4):
        objs[(0x6402, ch)] = i32(counts[ch - 1])
        objs[(0x6421, ch)] = u8(7)
        objs[(0x6426, ch)] = u32(0)
    return MockNode(node_id, objs, product="esd CAN-CBX-AI420")


def wago_750(
    node_id: int, *, counts: tuple[int, int, int, int] = (0, 0, 0, 0), prefix: Iterable[int] = ()
) -> MockNode:
    """WAGO 750 CANopen coupler with analog input modules (§3 [WAGO129]): 0x6401 16-bit inputs,
    0x6423 BOOLEAN. [A]: TPDO1 0x180+id maps four 16-bit inputs (8 bytes), type 255, device type
    0x00040191, vendor 0x21. ``prefix``: extra mapping entries put before the inputs (e.g. a
    manufacturer object) to exercise decoding of objects the master does not know."""
    prefix = list(prefix)
    objs = communication(node_id, device_type=0x00040191, vendor=0x21, name="750-347")
    objs |= tpdo(
        1,
        0x180 + node_id,
        255,
        prefix + [0x64010110, 0x64010210, 0x64010310, 0x64010410][: 4 - len(prefix)],
    )
    objs |= {(0x6401, 0): u8(4, "ro"), (0x6423, 0): boolean(False)}
    for ch in (1, 2, 3, 4):
        objs[(0x6401, ch)] = i16(counts[ch - 1])
    for entry in prefix:
        index, sub, bits = entry >> 16, entry >> 8 & 0xFF, entry & 0xFF
        if not 1 <= index <= 7:
            objs.setdefault((index, sub), Obj({8: "B", 16: "H", 32: "I"}[bits], 0, "ro", True))
    return MockNode(node_id, objs, product="WAGO 750")


PRESETS: Mapping[str, Callable[..., MockNode]] = {
    "danfoss_dst_p92c": danfoss_dst_p92c,
    "wika_d20_9": wika_d20_9,
    "jumo_cantrans_p": jumo_cantrans_p,
    "temposonics_e": temposonics_e,
    "esd_cbx_ai420": esd_cbx_ai420,
    "wago_750": wago_750,
}
