"""SCPI as the simulated 33500B reads it: message framing with binary blocks, the command tree's
mnemonics, a message's units and a unit's parameters (keywords, numbers with units, their count),
numbers in replies, the error texts."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass

INF_REPLY = 9.9e37  # what the instrument answers for INF [C]


_ERRORS = {
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -131: "Invalid suffix",
    -221: "Settings conflict",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
}


_NUMBER_RE = re.compile(r"^([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*([A-Za-z]*)$")


_MNEMONIC_RE = re.compile(r"^([A-Z]+)(\d*)$")


BLOCK_MARK = "\x00"  # a block's placeholder in a message: MARK + its index + MARK


def next_message(buf: bytes) -> tuple[bytes, list[bytes], bytes] | None:
    """The first complete program message of `buf`: (its bytes up to the LF, each IEEE 488.2
    block replaced by a placeholder, the blocks' data, the rest of `buf`), or None while it is
    incomplete. A definite-length block ``#<n><n digits: length><data>`` holds any bytes (a LF
    in it is data); an indefinite block ``#0<data>`` runs to the LF that ends the message.
    A LF inside a quoted string still ends the message (a string cannot hold one)."""
    out, i, quote = bytearray(), 0, 0
    blocks: list[bytes] = []
    while i < len(buf):
        c = buf[i]
        if c == 0x0A:
            return bytes(out), blocks, buf[i + 1 :]
        if quote:
            quote = 0 if c == quote else quote
        elif c in (0x22, 0x27):
            quote = c
        elif c == 0x23 and i + 1 < len(buf) and buf[i + 1] == 0x30:  # #0: to the end
            end = buf.find(b"\n", i + 2)
            if end < 0:
                return None
            blocks.append(buf[i + 2 : end])
            out += f"{BLOCK_MARK}{len(blocks) - 1}{BLOCK_MARK}".encode()
            return bytes(out), blocks, buf[end + 1 :]
        elif c == 0x23 and i + 1 < len(buf) and 0x31 <= buf[i + 1] <= 0x39:
            n = buf[i + 1] - 0x30
            digits = buf[i + 2 : i + 2 + n]
            if len(digits) < n:
                return None
            if digits.isdigit():
                start = i + 2 + n
                if len(buf) < start + int(digits):
                    return None
                blocks.append(buf[start : start + int(digits)])
                out += f"{BLOCK_MARK}{len(blocks) - 1}{BLOCK_MARK}".encode()
                i = start + int(digits)
                continue
        out.append(c)
        i += 1
    return None


class _CmdError(Exception):
    """Raised inside a handler: queue `code` and stop executing this message unit."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


def _nr3(value: float) -> str:
    """SCPI NR3 as the 33500 writes it: sign, 16 significant digits, signed 2-digit exponent."""
    if math.isinf(value) or abs(value) >= INF_REPLY:
        return "+9.900000000000000E+37"  # 9.9E+37 is not exact in binary: written literally
    return f"{value:+.15E}"


def _short(name: str) -> str:
    return "".join(c for c in name if c.isupper() or c.isdigit())


@dataclass
class _Node:
    short: str
    long: str
    optional: bool
    suffix: bool  # accepts the numeric suffix 1

    def matches(self, mnemonic: str) -> bool:
        m = _MNEMONIC_RE.match(mnemonic)
        if not m:
            return False
        letters, digits = m.groups()
        if digits and not (self.suffix and int(digits) == 1):
            return False
        return letters in (self.short, self.long)


def _compile(pattern: str) -> list[_Node]:
    """``?SOURce#:FREQuency:?CW`` -> nodes; ``?`` = optional node, ``#`` = suffix 1 allowed
    (the manual writes this ``[SOURce[1]:]FREQuency[:CW]``)."""
    nodes = []
    for part in pattern.split(":"):
        optional = part.startswith("?")
        part = part.lstrip("?")
        suffix = part.endswith("#")
        part = part.rstrip("#")
        nodes.append(_Node(_short(part).upper(), part.upper(), optional, suffix))
    return nodes


def _match(nodes: list[_Node], mnemonics: list[str]) -> bool:
    if not nodes:
        return not mnemonics
    head, rest = nodes[0], nodes[1:]
    if mnemonics and head.matches(mnemonics[0]) and _match(rest, mnemonics[1:]):
        return True
    return head.optional and _match(rest, mnemonics)


Handler = Callable[[list[str], bool], "str | None"]


def split_unquoted(text: str, sep: str) -> list[str] | None:
    """Split at `sep` outside double/single quotes; None for an unterminated quote."""
    parts, cur, quote = [], [], ""
    for c in text:
        if quote:
            cur.append(c)
            if c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
            cur.append(c)
        elif c == sep:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(c)
    if quote:
        return None
    parts.append("".join(cur))
    return parts


def keyword(arg: str, *names: str) -> str | None:
    """The keyword (its short form) that `arg` spells, short or long form, or None."""
    a = arg.upper()
    for n in names:
        if a in (_short(n).upper(), n.upper()):
            return _short(n).upper()
    return None


def nargs(args: list[str], lo: int, hi: int) -> None:
    """-109 for fewer than `lo` parameters, -108 for more than `hi`."""
    if len(args) < lo:
        raise _CmdError(-109)
    if len(args) > hi:
        raise _CmdError(-108)


def number(
    arg: str,
    units: dict[str, float],
    *,
    minmax: tuple[float, float],
    default: float,
    extra: dict[str, float] | None = None,
) -> tuple[float, bool]:
    """Parse a numeric parameter; returns (value, is_keyword). `units` maps suffix -> factor
    (the empty suffix must be listed); `extra` more keywords (INFinity) and their values."""
    kw = keyword(arg, "MINimum", "MAXimum", "DEFault")
    if kw == "MIN":
        return minmax[0], True
    if kw == "MAX":
        return minmax[1], True
    if kw == "DEF":
        return default, True
    if extra:
        for name, value in extra.items():
            if keyword(arg, name):
                return value, True
    m = _NUMBER_RE.match(arg)
    if not m:
        raise _CmdError(-104)
    value, suffix = float(m.group(1)), m.group(2).upper()
    if suffix not in units:
        raise _CmdError(-131)
    return value * units[suffix], False
