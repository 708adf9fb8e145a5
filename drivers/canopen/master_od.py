"""The object dictionary the master gives each sensor's canopen RemoteNode: the CiA 301
communication objects and the objects a TPDO may map."""

from __future__ import annotations

from collections.abc import Sequence

import canopen
from canopen import objectdictionary as odm

from drivers.canopen.codes import _OD_TYPES, MAPPED_TYPES


# ============================================================================ object dictionary
def _var(
    name: str, index: int, sub: int, dtype: int, access: str = "rw", mappable: bool = False
) -> odm.ODVariable:
    v = odm.ODVariable(name, index, sub)
    v.data_type, v.access_type, v.pdo_mappable = dtype, access, mappable
    return v


def _record(
    name: str, index: int, members: Sequence[tuple[int, str, int, str]], mappable: bool = False
) -> odm.ODRecord:
    r = odm.ODRecord(name, index)
    r.add_member(_var("highest sub-index supported", index, 0, odm.UNSIGNED8, "ro"))
    for sub, mname, dtype, access in members:
        r.add_member(_var(mname, index, sub, dtype, access, mappable))
    return r


def _array(name: str, index: int, fmt: str, n: int = 8) -> odm.ODRecord:
    return _record(
        name,
        index,
        [(s, f"{name} {s}", _OD_TYPES[fmt], "ro") for s in range(1, n + 1)],
        mappable=True,
    )


def master_objects() -> list[odm.ODVariable | odm.ODRecord]:
    """The objects the master needs to address (CiA 301 + every mapped object in MAPPED_TYPES)."""
    U8, U16, U32, STR = odm.UNSIGNED8, odm.UNSIGNED16, odm.UNSIGNED32, odm.VISIBLE_STRING
    objs: list[odm.ODVariable | odm.ODRecord] = [
        _var("device type", 0x1000, 0, U32, "ro"),
        _var("error register", 0x1001, 0, U8, "ro"),
        _var("synchronous window length", 0x1007, 0, U32),
        _var("device name", 0x1008, 0, STR, "const"),
        _var("hardware version", 0x1009, 0, STR, "const"),
        _var("software version", 0x100A, 0, STR, "const"),
        _var("producer heartbeat time", 0x1017, 0, U16),
        _record(
            "identity",
            0x1018,
            [
                (1, "vendor id", U32, "ro"),
                (2, "product code", U32, "ro"),
                (3, "revision", U32, "ro"),
                (4, "serial number", U32, "ro"),
            ],
        ),
        _var("synchronous counter overflow value", 0x1019, 0, U8),
    ]
    for n in range(4):
        objs.append(
            _record(
                f"TPDO{n + 1} communication",
                0x1800 + n,
                [
                    (1, "COB-ID", U32, "rw"),
                    (2, "transmission type", U8, "rw"),
                    (3, "inhibit time", U16, "rw"),
                    (5, "event timer", U16, "rw"),
                    (6, "SYNC start value", U8, "rw"),
                ],
            )
        )
        mapping = _record(
            f"TPDO{n + 1} mapping",
            0x1A00 + n,
            [(s, f"mapped object {s}", U32, "rw") for s in range(1, 9)],
        )
        mapping[0].access_type = "rw"
        objs.append(mapping)
    for index, (fmt, _) in MAPPED_TYPES.items():
        if index < 0x1000:
            objs.append(
                _var(f"dummy {MAPPED_TYPES[index][1]}", index, 0, _OD_TYPES[fmt], "ro", True)
            )
        elif index == 0x2090:
            objs.append(_var("process value as integer", index, 0, odm.INTEGER32, "ro", True))
        else:
            objs.append(_array(f"object 0x{index:04X}", index, fmt))
    return objs


def build_od(path: str | None, node_id: int) -> odm.ObjectDictionary:
    """The device's EDS/DCF (``canopen.import_od``) if given, completed with ``master_objects()``."""
    od = canopen.import_od(path, node_id) if path else odm.ObjectDictionary()
    for obj in master_objects():
        if obj.index not in od:
            od.add_object(obj)
    return od
