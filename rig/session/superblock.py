"""The HDF5 superblock of a session file, read by hand: checked before HDF5 sees a file (a
truncated or foreign file is a one-line SessionFileError, not minutes of SWMR retries) and, after
a crash, its "open for SWMR writing" flags cleared and its recorded end moved on to the file's
(what `h5clear --status --increment=0` does), with lookup3, the checksum of HDF5's metadata.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from rig.session.layout import SessionFileError


_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_FLAG_WRITE, _FLAG_SWMR = 0x01, 0x04  # superblock v2/v3 status flags (file open for write, SWMR)


@dataclass(frozen=True)
class Superblock:
    offset: int  # where the superblock starts (0, 512, 1024, ...)
    version: int
    flags: int  # status flags (versions 2/3; 0 for older superblocks)
    base: int  # base address
    eof: int  # the end-of-file address HDF5 recorded (relative to base)
    size: int  # the file's size on disk
    checksum_ok: bool  # versions 2/3: the superblock's checksum; True for older ones

    @property
    def swmr_writing(self) -> bool:
        return bool(self.flags & _FLAG_SWMR)

    @property
    def truncated(self) -> bool:
        return self.base + self.eof > self.size


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & 0xFFFFFFFF


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hashlittle (the checksum of HDF5's metadata), written from its
    published description: 12-byte blocks mixed into three 32-bit words, the tail zero-padded."""
    m = 0xFFFFFFFF
    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & m
    i = 0
    while n - i > 12:
        a = (a + int.from_bytes(data[i : i + 4], "little")) & m
        b = (b + int.from_bytes(data[i + 4 : i + 8], "little")) & m
        c = (c + int.from_bytes(data[i + 8 : i + 12], "little")) & m
        a = (a - c) & m
        a ^= _rot(c, 4)
        c = (c + b) & m
        b = (b - a) & m
        b ^= _rot(a, 6)
        a = (a + c) & m
        c = (c - b) & m
        c ^= _rot(b, 8)
        b = (b + a) & m
        a = (a - c) & m
        a ^= _rot(c, 16)
        c = (c + b) & m
        b = (b - a) & m
        b ^= _rot(a, 19)
        a = (a + c) & m
        c = (c - b) & m
        c ^= _rot(b, 4)
        b = (b + a) & m
        i += 12
    if n - i == 0:
        return c
    tail = data[i:] + bytes(12 - (n - i))
    a = (a + int.from_bytes(tail[0:4], "little")) & m
    b = (b + int.from_bytes(tail[4:8], "little")) & m
    c = (c + int.from_bytes(tail[8:12], "little")) & m
    c ^= b
    c = (c - _rot(b, 14)) & m
    a ^= c
    a = (a - _rot(c, 11)) & m
    b ^= a
    b = (b - _rot(a, 25)) & m
    c ^= b
    c = (c - _rot(b, 16)) & m
    a ^= c
    a = (a - _rot(c, 4)) & m
    b ^= a
    b = (b - _rot(a, 14)) & m
    c ^= b
    c = (c - _rot(b, 24)) & m
    return c


def _sb_v23_len(head: bytes, o: int) -> int:
    return 12 + 4 * head[o + 9]  # up to the checksum: 12 bytes + 4 addresses


def superblock(path: str | os.PathLike) -> Superblock:
    """Read the HDF5 superblock of `path` (SessionFileError if it is not an HDF5 file)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        with p.open("rb") as fh:
            off = 0
            while True:
                fh.seek(off)
                head = fh.read(96)
                if head[:8] == _SIGNATURE:
                    break
                off = 512 if off == 0 else off * 2
                if off >= size or off > (1 << 30):
                    raise SessionFileError(
                        f"{p}: not a meha-rig session file: not an HDF5 file (no HDF5 signature)"
                    )
    except OSError as e:
        raise SessionFileError(f"{p}: cannot be read ({e.strerror or e})") from None
    ver = head[8] if len(head) > 8 else -1
    try:
        if ver in (2, 3):
            so = head[9]
            if so not in (2, 4, 8) or len(head) < 12 + 4 * so + 4:
                raise ValueError
            addr = [
                int.from_bytes(head[12 + k * so : 12 + (k + 1) * so], "little") for k in range(4)
            ]
            n = _sb_v23_len(head, 0)
            ok = lookup3(head[:n]) == int.from_bytes(head[n : n + 4], "little")
            return Superblock(off, ver, head[11], addr[0], addr[2], size, ok)
        if ver in (0, 1):
            so = head[13]
            base_at = 24 + (4 if ver == 1 else 0)
            if so not in (2, 4, 8) or len(head) < base_at + 4 * so:
                raise ValueError
            addr = [
                int.from_bytes(head[base_at + k * so : base_at + (k + 1) * so], "little")
                for k in range(4)
            ]
            return Superblock(off, ver, 0, addr[0], addr[2], size, True)
    except (ValueError, IndexError):
        pass
    raise SessionFileError(
        f"{p}: not a meha-rig session file: not a readable HDF5 file "
        f"(superblock version {ver} unknown or cut short)"
    )


def _check_superblock(p: Path) -> Superblock:
    sb = superblock(p)
    if not sb.checksum_ok:
        raise SessionFileError(f"{p}: damaged (the HDF5 superblock's checksum does not match)")
    if sb.truncated:
        raise SessionFileError(
            f"{p}: truncated ({sb.size} bytes on disk, HDF5 recorded "
            f"{sb.base + sb.eof}): the file was cut short (copy interrupted?)"
        )
    return sb


def _clear_swmr_flags(p: Path, sb: Superblock) -> None:
    """Clear the "open for (SWMR) writing" status flags of a v2/v3 superblock in place and set
    its end-of-file address to the file's size where it was recorded short (what `h5clear -s
    --increment=0` does), its checksum recomputed. A SWMR writer killed between writing a chunk
    and its next superblock flush leaves the recorded address behind the chunks its index
    already holds: a plain reader refuses them ("addr overflow") until it is moved on."""
    with p.open("r+b") as fh:
        fh.seek(sb.offset)
        head = bytearray(fh.read(96))
        so = head[9]
        n = _sb_v23_len(bytes(head), 0)
        head[11] &= ~(_FLAG_WRITE | _FLAG_SWMR) & 0xFF
        eof_at = 12 + 2 * so  # base, extension, end-of-file, root: addresses of `so` bytes
        head[eof_at : eof_at + so] = max(sb.eof, sb.size - sb.base).to_bytes(so, "little")
        head[n : n + 4] = lookup3(bytes(head[:n])).to_bytes(4, "little")
        fh.seek(sb.offset)
        fh.write(bytes(head[: n + 4]))
        fh.flush()
        os.fsync(fh.fileno())
