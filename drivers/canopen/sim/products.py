"""Simulated CANopen products at their factory defaults, and the simulated rig's node set.

Each class is one product as its manual describes it (../shared/INSTRUMENTS.md §3-§5), built on the
CiA 301 engine in `drivers.canopen.sim.cia301`. Where the manual is silent a choice was made; every such
choice is marked [A] below and in the class docstrings (verify on the bench before relying on it).
Facts from the manuals are [C]; inferences [I].

Products and their factory defaults
-----------------------------------
Common [A] choices: heartbeat 0x1017 = 0 (off) for every product (Temposonics: [C]); no SYNC
window (0x1007 = 0); 0x1019 = 0; EMCY inhibit 0x1015 = 0; error history 0x1003 with 4 entries;
node-ID / bit rate are whatever the constructor gets (no LSS); serial number = 1000 + node-ID.
Vendor-IDs not in a manual are 0 ("not assigned"), product codes/revisions are placeholders.

* `DanfossDSTP92C` (CiA 404 pressure): device type 0x00000194 ([C] low word 0x0194, [A] high word
  0); TPDO1 0x180+id [C] with 0x1A00:01 = 0x91300120 (pressure INT32, 0x9130:01), :02 = 0x61500108
  (status UINT8, 0x6150:01), :03/:04 = 0 [C] -> DLC 5; [A] transmission type 255 with event timer
  100 ms; TPDO2-4 absent [A]. 0x6131:01 unit = bar (0x004E0000) [A], 0x6132:01 = 3 decimals [A], both
  writable [A]; value = INT32 / 10^digits in the 0x6131 unit [C]; 0x6130:01 REAL32 = the same value
  [C]. 0x6150 status [A]: 0 = valid, b0 sensor faulty (value invalid, INT32/REAL32 read 0),
  b1 overrange, b2 underrange (JUMO's documented layout, borrowed), against a measuring range of
  -1 .. 40 bar gauge [A]. `sensor_fault(True)` sets b0 and sends EMCY 0x5000 (register 0x01) [A].
* `WikaD209` (CiA 404 pressure): vendor 0x47 [C]; device type 0x00000194 [A high word];
  TPDO1 0x180+id, DLC 4, 0x1A00:01 = 0x20900020 (0x2090:00 INT32 "process value as integer") [C];
  remappable to 0x6130:01 REAL32 [C], mapping changes only in PRE-OPERATIONAL, else 0x08000022 [C];
  0x1A00:00 = 0 stops PDO data [C]; [A] type 255 + 100 ms event timer; 0x2090 scaling [A] = the
  CiA 404 rule of 0x9130 (PV x 10^(0x6132) in the 0x6131 unit), unit bar and 3 decimals [A].
  No 0x6150 status object ([I] not in the manual's object list); `sensor_fault` -> EMCY 0x5000 [A]
  and value 0. Beyond its measuring range it sends the value as measured, with no flag and no
  EMCY [A: the manual names no over-range behaviour]; the driver judges it by the rig file's range. `save`/`load` cover exactly 0x1017, 0x1800, 0x1A00, 0x6131, 0x6132, 0x61A1, 0x2330
  [C, the modelled subset of the manual's list]; 0x2330 auto-operational UINT8 (1 = on) [C object,
  A coding], default 0 [A]; 0x61A1 filter constant stored only [A].
* `JumoCANtransP` (CiA 404 pressure): TPDO1 0x180+id, DLC 5, **fixed** mapping 0x9130:01 INT32 +
  0x6150:01 status [C]: every 0x1A00 sub-index is read-only (abort 0x06010002) [C];
  status b0 sensor faulty -> value invalid, b1 overrange, b2 underrange [C]; 0x2002 EMCY repeat
  time [ms] default 1000, 0 = once [C]: while an error is active its EMCY is repeated; [A] type 255
  + 100 ms, vendor 0, unit bar, 3 decimals, range -1 .. 40 bar, `sensor_fault` -> EMCY 0x5000;
  beyond the range the status bit with the value as measured (the value is [A]).
  (The JUMO default node-ID 124 and 500 kbit/s [C] are the caller's choice here; TPDO5 of the twin
  probe models is not modelled.)
* `TemposonicsE` (CiA 406 position): TPDO1 COB-ID 0x40000180+id, type 254, inhibit 0, event timer
  1 ms, mapping 0x60200120 position INT32, 0x60300110 velocity INT16, 0x64000108 work-area state
  UINT8 -> DLC 7 [C]; TPDO2-4 0xC0000280/380/480+id (not valid) mapping magnets 2-4 [C/I]; 0x6200
  cyclic timer [ms] = 1, [A] kept equal to 0x1800:05 (a write to either sets both); heartbeat 0
  [C]; one EMCY after every boot-up [C], [A] content 0x0000 / register 0 / zeros; 0x6005:01 position
  step [0.001 µm] = 1000 (1 µm) [A], 0x6005:02 velocity step [0.01 mm/s] = 10 (0.1 mm/s) [A], both
  writable [A]; position = round(x_L / step), velocity = round(v_L / step) saturated at INT16 [A];
  0x6400 work-area state always 0 [A]; 0x6503 alarms (b0 missing magnet), 0x6504 = 0x0001 [C];
  vendor 0x40 (MTS, [C] for the T-Series, [I] for E); device type 0x00000196 [A high word];
  device name "Temposonics E" [A]; `save` answers after 25 ms [C: >= 20 ms].
  `magnet_missing(True)`: 0x6503 b0 set, EMCY 0x5000 (hardware, from the manual's code list) with
  error register 0x81 ("transducer" [C]) and manufacturer byte 0 = 0x6503 low byte [A]; position
  held at the last valid value (or 0 with ``missing_position="zero"``), velocity 0 [A];
  `magnet_missing(False)` clears 0x6503 and sends EMCY 0x0000.
* `EsdCbxAi420` (CiA 401 analog input, 4 channels, 20 bit): device type 0x00040191 ([C] low word,
  [A] high word: analog input bit 18); vendor 0x17 ([C] for the esd THERMO), product 0x23030002
  ([I] from the order number C.3030.02); TPDO1 not valid and empty [C "unused"]; TPDO2 0x280+id =
  0x6402:01, :02 INT32, TPDO3 0x380+id = 0x6402:03, :04 [C], both [A] type 255, event timer 0;
  TPDO4 not valid [A]. 0x6421:n = 7 [C], 0x6423 global interrupt enable = FALSE [A per profile],
  0x6424/0x6425 limits 0, 0x6426:n delta = 0 [C]; with 0x6423 TRUE a conversion triggers a channel
  when (b0) v > upper, (b1) v < lower, (b2) |v - last sent| >= delta, (b3) last - v >= delta,
  (b4) v - last >= delta ([A] ">=" so that delta 0 triggers every conversion, as the manual
  says); conversions every 10 ms [A]. Counts = round(V x 2^19 / 10 V), saturated at the 20-bit
  range [A]. Inputs: ch1 = coil current monitor = i x `current_monitor_v_per_a` (default 1 V/A
  [A]), ch2 = coil voltage monitor = U x `voltage_monitor_v_per_v` (default 0.1 V/V [A]), ch3/ch4
  unconnected = 0 V [A] (the A1230's monitor factors are in no manual found).

Plant channels (the node set's sampler): ``p_ch p_h p_l p_acc`` [Pa], ``x_L`` [m], ``v_L`` [m/s],
``i`` [A], ``U`` [V]. Every channel has a :class:`Sensing` (noise sigma, offset, rounding quantum
in the channel's SI unit) applied before the product's own encoding, drawn from a per-node rng
seeded with ``[seed, node_id]``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from drivers.canopen.sim.od import Access, DataType

__all__ = ["Sensing"]

U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
I16, I32, F32 = DataType.INTEGER16, DataType.INTEGER32, DataType.REAL32
RO, RW = Access.RO, Access.RW

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1


EMCY_HARDWARE = 0x5000  # CiA 301 "device hardware"


@dataclass(frozen=True)
class Sensing:
    """A simulated channel's imperfections in the channel's SI unit: measured = gain * truth +
    offset + N(0, sigma), rounded to a multiple of `quantum` (if > 0)."""

    sigma: float = 0.0
    offset: float = 0.0
    quantum: float = 0.0
    gain: float = 1.0  # a % of reading error: 1 + its fraction


#: standard normal draws, one per call (a node's noise, shared by its channels)
Normals = Callable[[], float]

NORMALS_BLOCK = 1024  # draws taken from the generator at once


def normals(rng: np.random.Generator) -> Normals:
    """`rng`'s standard normal draws, one per call, drawn from it in blocks: the same numbers in
    the same order as one ``rng.standard_normal()`` call each (numpy fills a block draw by
    draw), at half a scalar call's cost (the per-SYNC path reads eight channels). The generator
    must be this one's alone (a draw ahead of time would shift anybody else's)."""

    def draws() -> Iterator[float]:
        while True:
            yield from rng.standard_normal(NORMALS_BLOCK).tolist()

    return draws().__next__


class _Channel:
    """One plant key read through a :class:`Sensing` with its own noise: a node's
    :func:`normals` (shared by its channels), or a generator of the caller's (one scalar draw
    per read)."""

    __slots__ = ("key", "sigma", "offset", "quantum", "gain", "_normal")

    def __init__(self, key: str, sensing: Sensing, rng: np.random.Generator | Normals) -> None:
        self.key = key
        self.sigma, self.offset, self.quantum = sensing.sigma, sensing.offset, sensing.quantum
        self.gain = sensing.gain
        self._normal = rng.standard_normal if isinstance(rng, np.random.Generator) else rng

    def read(self, sample: Mapping[str, float]) -> float:
        x = self.gain * sample[self.key] + self.offset
        if self.sigma:
            x += self.sigma * self._normal()
        if self.quantum:
            x = round(x / self.quantum) * self.quantum
        return x


def _clamp(v: int, lo: int, hi: int) -> int:
    return lo if v < lo else min(v, hi)


def _rng(seed: int, node_id: int) -> Normals:
    """A node's noise: its own generator, seeded with [seed, node_id]."""
    return normals(np.random.default_rng([seed, node_id]))
