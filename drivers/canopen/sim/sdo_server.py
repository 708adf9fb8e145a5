"""A simulated node's SDO server (CiA 301): expedited and segmented transfers, the CiA 301 write
rules, store/restore."""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import can

from drivers.canopen.sim.od import (
    FRAME_29BIT,
    MAX_MAPPED,
    MAX_PDO_BITS,
    PDO_NOT_VALID,
    SDO_TX_BASE,
    SIGNATURE_LOAD,
    SIGNATURE_SAVE,
    Abort,
    ObjectDictionary,
    OdEntry,
    SdoAbort,
    Value,
)
from drivers.canopen.sim.tpdo import NodeStats, Schedule, Send, Tpdo


@dataclass(slots=True)
class _Transfer:
    """An SDO segmented transfer in progress."""

    entry: OdEntry
    download: bool
    toggle: int = 0
    size: int | None = None
    data: bytearray = field(default_factory=bytearray)
    pos: int = 0


class SdoApplication(Protocol):
    """What the SDO server asks of the device it serves (its node: the product's hooks)."""

    @property
    def process_keys(self) -> frozenset[tuple[int, int]]:
        """The objects an upload refreshes from the plant first."""
        ...

    def refresh(self, sample: Mapping[str, float]) -> None: ...

    def check_write(self, entry: OdEntry, value: Value) -> None:
        """The product's write rules, before the CiA 301 ones (raise SdoAbort)."""

    def storable(self, entry: OdEntry) -> bool: ...

    def written(self, entry: OdEntry, value: Value) -> None:
        """A download was stored in `entry`."""


class SdoServer:
    """The SDO server a :class:`~drivers.canopen.sim.cia301.Node` owns: 0x600+id requests,
    0x580+id answers through `send` (a delayed answer through `schedule`), the CiA 301 write rules
    of the communication objects (against the node's TPDOs, `tpdos` by 0x18xx index), and
    store/restore into `stored` (the node's non-volatile memory). The node answers only in
    PRE-OPERATIONAL and OPERATIONAL and holds its lock around every call."""

    def __init__(
        self,
        od: ObjectDictionary,
        node_id: int,
        app: SdoApplication,
        *,
        send: Send,
        schedule: Schedule,
        stats: NodeStats,
        tpdos: Mapping[int, Tpdo],
        stored: dict[tuple[int, int], Value],
        store_delay_s: float = 0.0,
    ) -> None:
        self._od = od
        self._cob = SDO_TX_BASE + node_id
        self._app = app
        self._send = send
        self._schedule = schedule
        self._stats = stats
        self._tpdos = tpdos
        self._stored = stored
        self._store_delay_s = store_delay_s
        self._sdo: _Transfer | None = None

    def abort_transfer(self) -> None:
        """Forget a segmented transfer in progress (reset, STOPPED)."""
        self._sdo = None

    # ------------------------------------------------------------------ SDO server
    def on_sdo(self, msg: can.Message, sample: Callable[[], Mapping[str, float]]) -> None:
        """An SDO request (0x600+id). `sample()` gives the plant at the request's time."""
        data = bytes(msg.data)
        if len(data) != 8:
            return
        self._stats.sdo_requests += 1
        cs = data[0] >> 5
        if cs == 4:  # abort from the client
            self._sdo = None
            return
        index, sub = struct.unpack_from("<HB", data, 1)
        delay = 0.0
        try:
            if cs == 1:
                reply, delay = self._sdo_initiate_download(data, index, sub)
            elif cs == 0:
                reply, delay = self._sdo_download_segment(data)
            elif cs == 2:
                reply = self._sdo_initiate_upload(index, sub, sample)
            elif cs == 3:
                reply = self._sdo_upload_segment(data)
            else:  # block transfer and reserved
                raise SdoAbort(Abort.COMMAND)
        except SdoAbort as a:
            t = self._sdo
            if cs in (0, 3) and t is not None:
                index, sub = t.entry.index, t.entry.sub
            elif cs in (0, 3):
                index, sub = 0, 0
            self._sdo = None
            self._stats.sdo_aborts += 1
            reply = struct.pack("<BHBI", 0x80, index, sub, a.code)
            delay = 0.0
        cob = self._cob
        if delay > 0:

            def answer() -> None:
                self._send(cob, reply)

            self._schedule(time.monotonic() + delay, answer)
        else:
            self._send(cob, reply)

    def _sdo_initiate_download(self, data: bytes, index: int, sub: int) -> tuple[bytes, float]:
        self._sdo = None
        entry = self._od.find(index, sub)
        if not entry.access.writable:
            raise SdoAbort(Abort.READ_ONLY)
        expedited, size_given = data[0] & 0x02, data[0] & 0x01
        ok = struct.pack("<BHB4x", 0x60, index, sub)
        if expedited:
            if size_given:
                payload = data[4 : 8 - ((data[0] >> 2) & 0x03)]
            else:  # size not indicated: the type's size
                n = entry.dtype.size
                payload = data[4 : 4 + n] if n is not None and n <= 4 else data[4:8]
            return ok, self._download(entry, payload)
        size = struct.unpack_from("<I", data, 4)[0] if size_given else None
        n = entry.dtype.size
        if size is not None and n is not None and size != n:
            raise SdoAbort(Abort.LENGTH)
        self._sdo = _Transfer(entry, download=True, size=size)
        return ok, 0.0

    def _sdo_download_segment(self, data: bytes) -> tuple[bytes, float]:
        t = self._sdo
        if t is None or not t.download:
            raise SdoAbort(Abort.COMMAND)
        toggle = data[0] & 0x10
        if toggle != t.toggle:
            raise SdoAbort(Abort.TOGGLE)
        unused = (data[0] >> 1) & 0x07
        t.data += data[1 : 8 - unused]
        if t.size is not None and len(t.data) > t.size:
            raise SdoAbort(Abort.LENGTH)
        t.toggle ^= 0x10
        reply = bytes((0x20 | toggle,)) + bytes(7)
        delay = 0.0
        if data[0] & 0x01:  # last segment
            if t.size is not None and len(t.data) != t.size:
                raise SdoAbort(Abort.LENGTH)
            delay = self._download(t.entry, bytes(t.data))
            self._sdo = None
        return reply, delay

    def _sdo_initiate_upload(
        self, index: int, sub: int, sample: Callable[[], Mapping[str, float]]
    ) -> bytes:
        self._sdo = None
        entry = self._od.find(index, sub)
        if not entry.access.readable:
            raise SdoAbort(Abort.WRITE_ONLY)
        raw = self._upload(entry, sample)
        n = len(raw)
        if 0 < n <= 4:
            return struct.pack("<BHB", 0x43 | ((4 - n) << 2), index, sub) + raw + bytes(4 - n)
        self._sdo = _Transfer(entry, download=False, size=n, data=bytearray(raw))
        return struct.pack("<BHBI", 0x41, index, sub, n)

    def _sdo_upload_segment(self, data: bytes) -> bytes:
        t = self._sdo
        if t is None or t.download:
            raise SdoAbort(Abort.COMMAND)
        toggle = data[0] & 0x10
        if toggle != t.toggle:
            raise SdoAbort(Abort.TOGGLE)
        chunk = bytes(t.data[t.pos : t.pos + 7])
        t.pos += len(chunk)
        last = t.pos >= len(t.data)
        t.toggle ^= 0x10
        if last:
            self._sdo = None
        return (
            bytes((toggle | ((7 - len(chunk)) << 1) | int(last),)) + chunk + bytes(7 - len(chunk))
        )

    def _upload(self, entry: OdEntry, sample: Callable[[], Mapping[str, float]]) -> bytes:
        idx, sub = entry.index, entry.sub
        if idx in (0x1010, 0x1011) and sub >= 1:
            return entry.encode(1)  # bit 0: on command
        if idx == 0x1003 and sub >= 1 and sub > self._od.int_value(0x1003, 0):
            raise SdoAbort(Abort.NO_DATA)  # 0x1003:00 = the number of errors in the history
        if entry.key in self._app.process_keys:
            try:
                self._app.refresh(sample())
            except Exception:  # noqa: BLE001 - the plant failed
                self._stats.sample_errors += 1
                raise SdoAbort(Abort.HARDWARE) from None
        return entry.encode()

    def _download(self, entry: OdEntry, payload: bytes) -> float:
        """Check and store one SDO download; returns the reply delay [s]."""
        n = entry.dtype.size
        if n is not None and len(payload) != n:
            raise SdoAbort(Abort.LENGTH)
        value = entry.decode(payload)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if (entry.low is not None and value < entry.low) or (
                entry.high is not None and value > entry.high
            ):
                raise SdoAbort(Abort.VALUE)
        if entry.index in (0x1010, 0x1011) and entry.sub >= 1:
            return self._store_command(entry, int(value))
        self._app.check_write(entry, value)
        self._check_write_cia301(entry, value)
        entry.value = value
        self._app.written(entry, value)
        return 0.0

    def _store_command(self, entry: OdEntry, signature: int) -> float:
        sub = entry.sub
        lo, hi = {1: (0x0000, 0xFFFF), 2: (0x1000, 0x1FFF), 3: (0x6000, 0x9FFF)}.get(
            sub, (0x2000, 0x5FFF)
        )
        chosen = [e for e in self._od if lo <= e.index <= hi and self._app.storable(e)]
        if entry.index == 0x1010:
            if signature != SIGNATURE_SAVE:
                raise SdoAbort(Abort.CANNOT_STORE)
            for e in chosen:
                self._stored[e.key] = e.value
            return self._store_delay_s
        if signature != SIGNATURE_LOAD:
            raise SdoAbort(Abort.CANNOT_STORE)
        for e in chosen:
            self._stored.pop(e.key, None)
        return 0.0

    def _check_write_cia301(self, entry: OdEntry, value: Value) -> None:
        idx, sub = entry.index, entry.sub
        v = int(value) if isinstance(value, (int, bool)) else 0
        if idx == 0x1003:
            if v != 0:
                raise SdoAbort(Abort.VALUE)
        elif idx == 0x1005:
            if v & ~0x7FF:
                raise SdoAbort(Abort.VALUE)  # no SYNC production, 11-bit only
        elif idx == 0x1014:
            if v & 0x7FFFF800:
                raise SdoAbort(Abort.VALUE)
            cur = entry.as_int
            if not cur & PDO_NOT_VALID and not v & PDO_NOT_VALID and (v & 0x7FF) != (cur & 0x7FF):
                raise SdoAbort(Abort.VALUE)
        elif idx == 0x1019:
            if v == 1 or v > 240:
                raise SdoAbort(Abort.VALUE)
            p = self._od.get(0x1006)
            if p is not None and p.value:
                raise SdoAbort(Abort.DEVICE_STATE)
        elif 0x1800 <= idx <= 0x19FF:
            pdo = self._tpdos.get(idx)
            if pdo is None:
                return
            if sub == 1:
                ext = bool(v & FRAME_29BIT)
                if not ext and v & 0x1FFFF800:
                    raise SdoAbort(Abort.VALUE)
                new_valid = not v & PDO_NOT_VALID
                new_id = v & (0x1FFFFFFF if ext else 0x7FF)
                if pdo.valid and new_valid and (new_id != pdo.can_id or ext != pdo.extended):
                    raise SdoAbort(Abort.VALUE)
            elif sub == 2:
                if 241 <= v <= 253:
                    raise SdoAbort(Abort.VALUE)
            elif sub == 3:
                if pdo.valid:
                    raise SdoAbort(Abort.VALUE)
            elif sub == 6 and (pdo.valid or v > 240):
                raise SdoAbort(Abort.VALUE)
        elif 0x1A00 <= idx <= 0x1BFF:
            pdo = self._tpdos.get(idx - 0x200)
            if pdo is None:
                return
            if pdo.valid:
                raise SdoAbort(Abort.UNSUPPORTED)
            if sub == 0:
                if v > MAX_MAPPED:
                    raise SdoAbort(Abort.PDO_LENGTH)
                bits = 0
                for s in range(1, v + 1):
                    e = self._od.get(idx, s)
                    if e is None:
                        raise SdoAbort(Abort.PDO_LENGTH)
                    m = e.as_int
                    if m == 0:
                        raise SdoAbort(Abort.NOT_MAPPABLE)
                    self._mappable(m)
                    bits += m & 0xFF
                if bits > MAX_PDO_BITS:
                    raise SdoAbort(Abort.PDO_LENGTH)
            else:
                if pdo.map_count != 0:
                    raise SdoAbort(Abort.UNSUPPORTED)
                if v:
                    self._mappable(v)

    def _mappable(self, m: int) -> OdEntry:
        """Check one mapping entry: object exists, is mappable, length = its type's bits."""
        e = self._od.find(m >> 16, (m >> 8) & 0xFF)
        if not e.pdo_mappable or not e.access.readable or e.dtype.pdo_bits != (m & 0xFF):
            raise SdoAbort(Abort.NOT_MAPPABLE)
        return e
