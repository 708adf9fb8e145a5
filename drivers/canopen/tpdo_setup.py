"""How a sensor driver reads, switches and verifies the TPDO that carries its values
(INSTRUMENTS.md §0: canopen's save() order)."""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable, Mapping, Sequence

from canopen.pdo.base import PdoMap
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen.codes import _ABSENT, MAPPED_TYPES, PDO_NOT_VALID, RTR_NOT_ALLOWED
from drivers.canopen.node_sdo import NodeSdo
from drivers.canopen.sensor_types import MapEntry, SdoAbort, Tpdo
from drivers.core.errors import InstrumentTimeout, ProtocolError

log = logging.getLogger(__name__)


Carries = Callable[[Sequence[MapEntry]], bool]  # does this mapping carry the sensor's values?
Remap = Callable[[list[MapEntry]], "list[MapEntry] | None"]  # the mapping wanted (None: keep it)
FrameUnpack = Callable[[bytes], tuple[int | float, ...]]  # a frame's wanted values (frame_layout's)
NO_LAYOUT = struct.Struct("<")  # a decoder's struct before commissioning (decode checks the DLC)


def entries_of(pdo: PdoMap) -> list[MapEntry]:
    """A TPDO's mapping as canopen read it (zero-length entries dropped)."""
    return [MapEntry(v.index, v.subindex, v.length, v.offset or 0) for v in pdo.map if v.length]


class TpdoSetup:
    """Reading, switching and verifying a sensor's carrying TPDO: a part each sensor driver owns
    (issue 30), constructed with the node's SDO client; it works on that node's TPDOs.

    ``carrier(carries, wanted, remap)`` does the commissioning steps 4–6 of
    :mod:`drivers.canopen.sensors` and returns the TPDO as read back; ``remap_refused`` says why a
    remap asked for was not done (a fixed mapping), None otherwise.
    """

    def __init__(self, sdo: NodeSdo) -> None:
        self.sdo = sdo
        self.node = sdo.node
        self.remap_refused: str | None = None

    def carrier(self, carries: Carries, wanted: str, remap: Remap) -> Tpdo:
        """The TPDO that ``carries`` the values, switched to every SYNC (remapped as ``remap``
        says), read back and verified; ProtocolError if no TPDO carries them (``wanted`` names
        what was looked for) or the node did not take the switch."""
        maps = self.read_tpdos()
        number = self._find_carrier(maps, carries)
        if number is None:
            found = "; ".join(
                f"TPDO{n}: {', '.join(map(str, entries_of(p))) or 'empty'}" for n, p in maps.items()
            )
            raise ProtocolError(
                self.sdo.label,
                "read TPDO mapping",
                f"no TPDO maps {wanted} (read: {found or 'no TPDO'})",
            )
        pdo = maps[number]
        if self._switch(number, pdo, remap(entries_of(pdo))):
            self._read_pdo(number, pdo)
        if pdo.trans_type != 1 or not pdo.enabled:
            raise ProtocolError(
                self.sdo.label,
                f"read back TPDO{number}",
                f"transmission type {pdo.trans_type}, "
                f"{'valid' if pdo.enabled else 'not valid'}; wanted type 1, valid",
            )
        return self._verified(number, pdo)

    def _read_pdo(self, number: int, pdo: PdoMap) -> None:
        # canopen reads these only for types 254/255 and keeps old values otherwise: start clean
        pdo.inhibit_time = pdo.event_timer = pdo.sync_start_value = None
        try:
            pdo.read()
        except SdoAbortedError as e:
            raise SdoAbort(
                self.sdo.label,
                f"read TPDO{number}",
                self.sdo.node_id,
                0x1800 + number - 1,
                0,
                e.code,
            ) from e
        except SdoCommunicationError as e:
            raise InstrumentTimeout(
                self.sdo.label, f"read TPDO{number}", f"no SDO answer ({e})"
            ) from e

    def read_tpdos(self) -> dict[int, PdoMap]:
        """canopen's PdoMap.read() of every TPDO the node has (absent ones skipped)."""
        maps: dict[int, PdoMap] = {}
        assert self.node.tpdo.map is not None
        for number, pdo in self.node.tpdo.map.items():
            try:
                self._read_pdo(number, pdo)
            except SdoAbort as e:
                if e.code in _ABSENT:
                    continue
                raise
            maps[number] = pdo
        return maps

    @staticmethod
    def _find_carrier(maps: Mapping[int, PdoMap], carries: Carries) -> int | None:
        hits = [n for n, p in maps.items() if carries(entries_of(p))]
        hits.sort(key=lambda n: (not maps[n].enabled, n))
        return hits[0] if hits else None

    def _switch(self, number: int, pdo: PdoMap, target: list[MapEntry] | None) -> bool:
        """Transmission type 1, event timer 0, PDO valid; mapping ``target`` if not None.

        canopen ``PdoMap.save()`` order (§0), writing only what must change; True if anything was
        written. A mapping refused with 0x06010002 on the count write (fixed mapping, JUMO) is kept;
        any other refusal restores the old mapping and COB-ID (best effort) and raises."""
        com, mp = 0x1800 + number - 1, 0x1A00 + number - 1
        cob = pdo.cob_id or pdo.predefined_cob_id or 0
        if cob > 0x7FF:
            raise ProtocolError(
                self.sdo.label, f"read TPDO{number}", f"COB-ID 0x{cob:X} is not an 11-bit id"
            )
        rtr = 0 if pdo.rtr_allowed else RTR_NOT_ALLOWED
        need_type = pdo.trans_type != 1
        need_timer = bool(pdo.event_timer)  # read by canopen only for types 254/255
        if not (need_type or need_timer or not pdo.enabled or target is not None):
            return False
        if pdo.enabled:
            self.sdo.write(com, 1, "I", cob | PDO_NOT_VALID | rtr)  # (1) PDO not valid
        if need_type:
            self.sdo.write(com, 2, "B", 1)  # (2) every SYNC
        if need_timer:
            self.sdo.write(com, 5, "H", 0)  #     event timer off
        if target is not None:  # (3)-(5) mapping
            old = entries_of(pdo)
            try:
                self.sdo.write(mp, 0, "B", 0)
            except SdoAbort as e:
                if e.code != 0x06010002:
                    self._restore(
                        number, old, cob | rtr | (0 if pdo.enabled else PDO_NOT_VALID), False
                    )
                    raise
                self.remap_refused = f"TPDO{number} mapping is fixed: {e.detail}"
                log.warning(
                    "%s: %s; keeping %s",
                    self.sdo.label,
                    self.remap_refused,
                    ", ".join(map(str, old)),
                )
            else:
                try:
                    for k, entry in enumerate(target, 1):
                        self.sdo.write(mp, k, "I", entry.raw)
                    self.sdo.write(mp, 0, "B", len(target))
                except (SdoAbort, InstrumentTimeout):
                    self._restore(
                        number, old, cob | rtr | (0 if pdo.enabled else PDO_NOT_VALID), True
                    )
                    raise
        self.sdo.write(com, 1, "I", cob | rtr)  # (6) PDO valid
        return True

    def _restore(self, number: int, old: Sequence[MapEntry], cob_raw: int, mapping: bool) -> None:
        """Best effort after a refused remap: the old mapping back, then the old COB-ID."""
        mp = 0x1A00 + number - 1
        try:
            if mapping:
                for k, entry in enumerate(old, 1):
                    self.sdo.write(mp, k, "I", entry.raw)
                self.sdo.write(mp, 0, "B", len(old))
            self.sdo.write(0x1800 + number - 1, 1, "I", cob_raw)
        except (SdoAbort, InstrumentTimeout) as e:
            log.error(
                "%s: could not restore TPDO%d after a refused remap: %s", self.sdo.label, number, e
            )

    def _verified(self, number: int, pdo: PdoMap) -> Tpdo:
        """The mapping as the node holds it. canopen drops entries of objects absent from the
        dictionary (a warning only); if the entry count disagrees, read the raw entries instead."""
        entries = entries_of(pdo)
        mp = 0x1A00 + number - 1
        count = int(self.sdo.read(mp, 0, "B"))
        if count != len(pdo.map):
            entries, offset = [], 0
            for k in range(1, count + 1):
                raw = int(self.sdo.read(mp, k, "I"))
                bits = raw & 0xFF
                if bits:
                    entries.append(MapEntry(raw >> 16, raw >> 8 & 0xFF, bits, offset))
                    offset += bits
        return Tpdo(number, pdo.cob_id or 0, int(pdo.trans_type or 0), tuple(entries))

    def unsubscribe_canopen_pdos(self) -> None:
        """CanMaster decodes with a raw subscription (~2 µs, NOTES.md): drop canopen's callbacks."""
        net = self.node.network
        for pdo in (self.node.tpdo.map or {}).values():
            if pdo.cob_id and pdo.on_message in net.subscribers.get(pdo.cob_id, []):
                net.unsubscribe(pdo.cob_id, pdo.on_message)


def frame_layout(
    label: str, tpdo: Tpdo, wanted: Sequence[tuple[int, int]]
) -> tuple[struct.Struct, list[int | None]]:
    """A struct for the frame that unpacks only the ``wanted`` (index, sub) objects (everything
    else is skipped by its mapped length), and each one's position in the unpacked tuple
    (None: not mapped). ProtocolError (naming ``label``) for a wanted object not byte-aligned or
    mapped with a length other than its type's."""
    fmt, used = "<", 0
    pos: dict[tuple[int, int], int] = {}
    for e in tpdo.entries:
        key = (e.index, e.subindex)
        if key not in wanted or key in pos:
            continue
        code, tname = MAPPED_TYPES[e.index]
        size = struct.calcsize("<" + code)
        if e.offset % 8:
            raise ProtocolError(
                label,
                f"TPDO{tpdo.number} mapping",
                f"{e} starts at bit {e.offset}, not on a byte boundary",
            )
        if size * 8 != e.bits:
            raise ProtocolError(
                label,
                f"TPDO{tpdo.number} mapping",
                f"{e}: mapped with {e.bits} bits, {tname} has {size * 8}",
            )
        fmt += "x" * (e.offset // 8 - used) + code
        used = e.offset // 8 + size
        pos[key] = len(pos)
    fmt += "x" * (tpdo.dlc - used)
    return struct.Struct(fmt), [pos.get(k) for k in wanted]
