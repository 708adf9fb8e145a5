"""CANopen master-side drivers of the rig's SYNC-driven sensors, as the real products speak.

Every fact below comes from /work/shared/INSTRUMENTS.md (section given) with its marker:
**[C]** confirmed in the product's manual, **[I]** inferred, **[A]** assumed (verify on the bench).

How a sensor is brought up (called by drivers.canopen.master.CanMaster, node in PRE-OPERATIONAL)
------------------------------------------------------------------------------------------
``ping()`` reads 0x1000 (device type). ``commission()`` then, in this order (§0, §4, §5):

1. checks the profile number (low 16 bits of 0x1000) against the class' ``PROFILE``;
2. writes 0x1017 producer heartbeat = ``heartbeat_ms`` (first write; a Temposonics ships with it off);
3. writes 0x1019 SYNC counter overflow only if it differs from the node's value (0 = SYNC without
   counter, what canopen's SyncProducer sends, §8); writes 0x1007 sync window if asked and present;
4. reads the ACTUAL TPDO configuration of every TPDO the node has (``node.tpdo[n].read()``;
   absent TPDOs answer 0x06020000 and are skipped) and picks the one carrying this sensor's values;
5. switches it to transmission type 1 (every SYNC) with event timer 0, in canopen's ``save()`` order
   (§0: COB-ID with bit 31 → type → event timer → [0x1Axx:00 = 0, entries, count] → COB-ID valid),
   writing only what must change; the mapping is written only when the rig file asks for a remap.
   A fixed-mapping device answers 0x06010002 to the count write: the driver then keeps its mapping;
6. re-reads that TPDO (type 1 and valid, else ProtocolError), reads the scale objects (0x6131/0x6132,
   0x6005, constructor factors) and builds the decoder from the mapping read back (one precompiled
   ``struct`` and a scale); canopen's own PDO callbacks are unsubscribed (CanMaster decodes raw).

Devices (factory defaults; the drivers never rely on them, they read the device)
----------------------------------------------------------------------------------
================== ======= ============== ===== ============================================= ======
product            profile TPDO (COB-ID)  DLC   mapping (index:sub / bits)                    source
================== ======= ============== ===== ============================================= ======
Danfoss DST P92C   404     1 (0x180+id)   5     0x9130:01/32 INT32 + 0x6150:01/8 status       §4 [C]
WIKA D-20-9        404     1 (0x180+id)   4     0x2090:00/32 INT32 (→ 0x6130:01 REAL32, PRE-OP) §4 [C]
JUMO CANtrans p/pT 404     1 (0x180+id)   5     0x9130 + 0x6150, FIXED (aborts 0x06010002)    §4 [C]
esd CAN-CBX-THERMO 404     1              -     0x9130, 0x6131, 0x6132 (default 3)            §4 [C]
Temposonics E      406     1 (0x40000180  7     0x6020:01/32 + 0x6030:01/16 + 0x6400:01/8;    §5 [C]
                           +id), type 254,      0x6005:01 step 0.001 µm, :02 step 0.01 mm/s;
                           timer 1 ms           heartbeat off; power-on EMCY
esd CAN-CBX-AI420  401     2 (0x280+id)   8     0x6402:01/32 + 0x6402:02/32 (TPDO1 unused)    §3 [C]
WAGO 750 + AI      401     1 [A]          -     0x6401:0n/16                                  §3 [C]
================== ======= ============== ===== ============================================= ======

Decoding rules
--------------
* Pressure (CiA 404, §4): the value is whichever of 0x6130:01 REAL32, 0x9130:01 INT32, 0x2090:00
  INT32 the TPDO maps. INT32 → divided by 10**0x6132:n [C for 0x9130]; **[A]** 0x2090 ("process value
  as integer") is treated the same, with 0x6131:01/0x6132:01. REAL32 is already in the 0x6131 unit.
  Unit 0x6131 (CiA 303-2: prefix byte << 24 | unit byte << 16, **[A]** in §4; the esd THERMO defaults
  0x002D0000 °C / 0xFA260000 µV and ProMinent's bar = 0x004E0000 read the same way): Pa (0x22) or
  bar (0x4E, 1e5 Pa) with any decimal prefix, else ProtocolError. A mapped 0x6150 status ≠ 0 → not
  valid (JUMO: b0 sensor faulty, b1 overrange, b2 underrange [C]; Danfoss the same **[A]**, other
  bits **[A]**): b1 alone → +inf, b2 alone → -inf (*out of range*), anything else → NaN (invalid).
  Out of range too (±inf): a value beyond the transmitter's measuring range ``range_pa`` (the rig
  file's ``channels.<p>.range_mpa``, compared before calibration; none given: only the device's own
  flag counts, e.g. a WIKA D-20-9 has no status object). ``reported(frame)`` is then the reading
  the frame carries (calibrated), for the trip message. A REAL32 ±inf is out of range, NaN invalid.
* Position (CiA 406, §5): "0x6005:01 position step in 0.001 µm" means the *value* of 0x6005:01 counts
  units of 0.001 µm = 1 nm, so x[m] = counts × 0x6005:01 × 1e-9 (e.g. 1000 → 1 µm per count; the §5
  [I] "mm = INT32 × step[nm] × 1e-6" says the same). v[m/s] = counts × 0x6005:02 × 1e-5 (0.01 mm/s
  = 1e-5 m/s); the 16-bit velocity is signed (INTEGER16, **[I]** from the CiA 406 speed type).
  Work-area byte 0x6400: bit 0 "out of range" → position and velocity NaN (**[I]**: bit meanings from
  CiA 406 encoder manuals, not Temposonics'); bits 1/2 (user work-area limits) ignored.
  Magnet missing → NaN until the node's EMCY 0x0000: 0x6503 bit 0 at commissioning [C], or an EMCY
  with code 0xFF00 (**[A]**, the TR-Electronic LMRI convention) or error register bit 7 (Temposonics
  0x81 "transducer error" [C]; that magnet loss is reported so is **[I]**).
* Analog input (CiA 401, §3): 0x6402 INT32 (esd) or 0x6401 INT16 (WAGO lists Unsigned16; decoded
  signed, **[I]** per the frenzel+berg data sheet) in whichever TPDO maps both inputs;
  i[A] = counts × volts_per_count × amps_per_volt, u[V] = counts × volts_per_count × volts_per_volt
  (all three factors from the rig file, **[A]** §2–§3).
* Then per channel value_SI = scale × value + offset (``Calibration``, from the rig file).
* A mapped object the driver does not decode (dummy 0x0001–0x0007, manufacturer objects) is skipped
  by its mapped length; a needed object that is not byte-aligned is a ProtocolError.

EMCY (§0, §5): ``on_emcy`` names the code (product table, then CiA 301 codes, then classes) and
returns the effect: 0x0000 → "clear"; the Temposonics power-on EMCY (the first EMCY before
commissioning finished; re-armed by ``expect_power_on()`` after a node reset) → "ignore"; otherwise
the sensor's ``emcy_policy`` (a magnet-missing one at least "flag").
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import ClassVar

import canopen

from drivers.core.errors import ProtocolError
from drivers.core.instrument import Row
from drivers.canopen.codes import EMCY_COB_BASE, PROFILES, emcy_meaning
from drivers.canopen.master_od import build_od
from drivers.canopen.node_sdo import NodeSdo
from drivers.canopen.sensor_types import (
    Calibration,
    EmcyEffect,
    EmcyEvent,
    EmcyPolicy,
    MapEntry,
    SensorIdentity,
    Tpdo,
    _RANK,
)
from drivers.canopen.tpdo_setup import TpdoSetup

log = logging.getLogger(__name__)


class CanopenSensor:
    """A SYNC-driven CANopen sensor: what the three products share (see the module docstring).

    The network is injected; construction adds a ``canopen.RemoteNode`` to it. The sensor owns
    two parts built on that node (issue 30): ``sdo`` (:class:`NodeSdo`, typed SDO access) and
    ``pdos`` (:class:`TpdoSetup`, given ``sdo``: its carrying TPDO read, switched and verified).
    A product class (pressure.py, position.py, current_monitor.py) says which TPDO carries its
    values, reads its scale and builds its decoder (the methods "to be specialised" below); this
    class reads none of a product's attributes. ``decode`` is the hot path (CanMaster calls it
    for every TPDO, ~6000/s): the product's one ``struct.unpack_from`` and a scale.
    """

    KIND: ClassVar[str] = "sensor"
    PROFILE: ClassVar[int] = 0
    EMCY_TABLE: ClassVar[Mapping[int, str]] = {}

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channels: Sequence[tuple[str, str]],
        *,
        name: str | None = None,
        heartbeat_ms: int = 100,
        stuck_limit: int | None = None,
        emcy_policy: EmcyPolicy = "flag",
        calibration: Mapping[str, Calibration] | None = None,
        od: str | None = None,
        sdo_timeout_s: float = 0.3,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} outside 1..127")
        if not 0 <= heartbeat_ms <= 0xFFFF:
            raise ValueError(f"heartbeat_ms {heartbeat_ms} outside 0..65535")
        if emcy_policy not in _RANK:
            raise ValueError(f"emcy_policy {emcy_policy!r}: one of {sorted(_RANK)}")
        self.node_id = node_id
        self.channels: tuple[tuple[str, str], ...] = tuple((c, u) for c, u in channels)
        self.name = name or self.channels[0][0]
        self.heartbeat_ms = int(heartbeat_ms)
        self.stuck_limit = stuck_limit
        self.emcy_policy: EmcyPolicy = emcy_policy
        names = [c for c, _ in self.channels]
        cal = dict(calibration or {})
        unknown = set(cal) - set(names)
        if unknown:
            raise ValueError(
                f"calibration for unknown channel(s) {sorted(unknown)}; channels {names}"
            )
        self.calibration: tuple[Calibration, ...] = tuple(cal.get(c, Calibration()) for c in names)
        self.cob_id = 0
        self.payload_bytes = -1  # no frame decodes before commission()
        self.tpdo: Tpdo | None = None
        self.device_type: int | None = None
        self._commissioned = False
        self.node = canopen.RemoteNode(node_id, build_od(od, node_id))
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        network.add_node(self.node)
        self.sdo = NodeSdo(self.node, node_id, self.label)
        self.pdos = TpdoSetup(self.sdo)

    @property
    def label(self) -> str:
        return f"{self.KIND} node 0x{self.node_id:02X} ({self.name})"

    @property
    def emcy_cob_id(self) -> int:
        return EMCY_COB_BASE + self.node_id

    @property
    def remap_refused(self) -> str | None:
        """Why the remap the rig file asked for was not done (a fixed mapping); None otherwise."""
        return self.pdos.remap_refused

    # ------------------------------------------------------------------ bring-up
    def ping(self, attempts: int = 3) -> int:
        """SDO read of 0x1000 (device type), up to ``attempts`` times; returns it."""
        self.device_type = self.sdo.ping(attempts)
        return self.device_type

    def commission(self, *, sync_counter: int = 0, sync_window_us: int = 0) -> None:
        """Configure the node for SYNC acquisition (order in the module docstring); node in PRE-OP."""
        self._commissioned = False
        self._check_profile()
        self.sdo.write(0x1017, 0, "H", self.heartbeat_ms)
        self._sync_settings(sync_counter, sync_window_us)
        self.tpdo = self.pdos.carrier(self._carries, self._wanted_text(), self._remap)
        self._read_scaling(self.tpdo)
        self._build_decoder(self.tpdo)
        self.cob_id, self.payload_bytes = self.tpdo.cob_id, self.tpdo.dlc
        self.pdos.unsubscribe_canopen_pdos()
        self._commissioned = True
        log.info(
            "%s: TPDO%d 0x%03X type 1, DLC %d, mapping %s",
            self.label,
            self.tpdo.number,
            self.cob_id,
            self.payload_bytes,
            ", ".join(map(str, self.tpdo.entries)),
        )

    def _check_profile(self) -> None:
        if self.device_type is None:
            self.device_type = int(self.sdo.read(0x1000, 0, "I"))
        dt = self.device_type
        found = dt & 0xFFFF
        if found != self.PROFILE:
            raise ProtocolError(
                self.label,
                "read 0x1000:00 (device type)",
                f"device type 0x{dt:08X}: profile 0x{found:04X} "
                f"({PROFILES.get(found, 'unknown')}), expected 0x{self.PROFILE:04X} "
                f"({PROFILES.get(self.PROFILE, '?')}) for node 0x{self.node_id:02X}",
            )

    def _sync_settings(self, sync_counter: int, sync_window_us: int) -> None:
        have = self.sdo.try_read(0x1019, 0, "B")
        if have is None:
            if sync_counter:
                raise ProtocolError(
                    self.label,
                    "read 0x1019:00",
                    f"node has no SYNC counter object, SYNC counter {sync_counter} asked",
                )
        elif have != sync_counter:
            self.sdo.write(0x1019, 0, "B", sync_counter)
        if sync_window_us:
            window = self.sdo.try_read(0x1007, 0, "I")
            if window is None:
                log.info("%s: no 0x1007 (sync window), not set", self.label)
            elif window != sync_window_us:
                self.sdo.write(0x1007, 0, "I", sync_window_us)

    # ------------------------------------------------------------------ to be specialised
    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        raise NotImplementedError

    def _wanted_text(self) -> str:
        raise NotImplementedError

    def _remap(self, entries: list[MapEntry]) -> list[MapEntry] | None:
        return None

    def _read_scaling(self, tpdo: Tpdo) -> None:
        pass

    def _build_decoder(self, tpdo: Tpdo) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ hot path
    def decode(self, data: bytes) -> tuple[float, ...]:
        raise NotImplementedError

    def reported(self, data: bytes) -> tuple[float, ...]:
        """The reading a frame carries where ``decode`` says out of range (±inf); the class' own
        decode where it never does."""
        return self.decode(data)

    def quanta(self) -> dict[str, tuple[float, float]]:
        """channel -> (scale, offset) where the decoded value is ``count * scale + offset`` of an
        integer count in the frame (after commissioning; the session stores the counts)."""
        return {}

    def _dlc_error(self, data: bytes) -> ProtocolError:
        if not self._commissioned:
            return ProtocolError(
                self.label, "decode", "not commissioned: no mapping read yet", bytes(data)
            )
        return ProtocolError(
            self.label,
            f"TPDO{self.tpdo.number if self.tpdo else '?'} 0x{self.cob_id:03X}",
            f"DLC {len(data)}, the mapping read back gives {self.payload_bytes}",
            bytes(data),
        )

    # ------------------------------------------------------------------ EMCY
    def on_emcy(self, code: int, register: int, data: bytes) -> EmcyEvent:
        """Interpret an EMCY (§0): 0x0000 clears, anything else takes the sensor's policy."""
        meaning = emcy_meaning(code, self.EMCY_TABLE)
        effect: EmcyEffect = "clear" if code == 0 else self.emcy_policy
        return EmcyEvent(self.node_id, code, register, bytes(data), meaning, effect)

    # ------------------------------------------------------------------ display
    def identity(self) -> SensorIdentity:
        """For `rig devices`: 0x1018 identity, 0x1008–0x100A names where present, and the TPDO."""
        out: SensorIdentity = {"node_id": self.node_id, "kind": self.KIND, "name": self.name}
        out |= self.sdo.identity()
        if self.tpdo is not None:
            out |= {
                "tpdo": self.tpdo.number,
                "cob_id": f"0x{self.cob_id:03X}",
                "dlc": self.payload_bytes,
                "mapping": [str(e) for e in self.tpdo.entries],
            }
        if self.remap_refused:
            out["remap_refused"] = self.remap_refused
        return out

    def read_now(self) -> dict[str, float]:
        """One SDO reading of each channel in SI (display only, not on the rig clock)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ Instrument
    def identify(self) -> str:
        """The label and the 0x1018 identity (vendor, product code, revision, serial number)."""
        i = self.identity()
        hexed = {
            k: f"0x{v:08X}"
            for k in ("vendor", "product", "revision")
            if isinstance(v := i.get(k), int)
        }
        hexed["vendor"] = str(i.get("vendor_name", hexed.get("vendor", "")))
        parts = [
            f"{k} {hexed.get(k, i[k])}"
            for k in ("vendor", "product", "revision", "serial")
            if k in i
        ]
        name = i.get("device_name")
        return ", ".join([self.label + (f" {name}" if name else ""), *parts])

    def describe(self) -> list[Row]:
        """One SDO reading of each channel (`read_now`), with the channel's SI units."""
        units = dict(self.channels)
        return [Row(ch, v, units[ch]) for ch, v in self.read_now().items()]

    def safe_off(self) -> None:
        """Nothing to do: a sensor drives nothing."""

    def close(self) -> None:
        """Nothing of its own: the network is its master's (`CanMaster.close`)."""

    def _require_commissioned(self) -> None:
        if not self._commissioned:
            raise ProtocolError(self.label, "read_now", "not commissioned: scale not read yet")


__all__ = ["CanopenSensor"]
