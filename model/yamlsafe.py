"""The one strict YAML reader of protocols, rig files and parameter files.

It lives in `model` because `model` is the bottom layer: `drivers` and `rig` already import it, and
`model` imports neither of them, so all three file readers share this one module without a new
dependency edge. It needs only PyYAML (libyaml's parser when present, for speed).

What it refuses, each as one `YamlInputError` naming the line and the field:

- more than `max_bytes`, text that is not UTF-8, control characters (binary content);
- YAML anchors (`&a`) and aliases (`*a`): none of these files needs them, and they are refused
  while the document is composed, at the first anchor, so an alias bomb (billion laughs) is never
  expanded;
- nesting deeper than `max_depth` mappings and lists (checked before each level is entered: no
  recursion error, however deep the input), more than `max_nodes` nodes;
- tags other than YAML's plain ones (`!!python/object`, `!!binary`, `!!set`, ...);
- the same key twice in one mapping;
- numbers that are not finite: `.nan`, `.inf`, `1.0e+400` (which overflows to inf), and a plain
  `1e400` (text to YAML 1.1, but a float overflow to any reader that converts it); `.inf` only
  where the caller allows it (`allow_inf`, field names such as `generator.load_ohm`);
- integers of more than 64 bits.

    doc = load_text(read_text(path))        # YamlInputError, or OSError from reading
    doc.data                                # dicts, lists, str, int, float, bool, None, dates
    line_of(doc.root, ("sweeps", 0, "values"))
"""

from __future__ import annotations

import datetime
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn, Sequence, Union

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, MappingStartEvent, SequenceStartEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode
from yaml.resolver import Resolver

try:  # libyaml's parser (C); the composition stays ours, in Python, with the checks below
    from yaml.cyaml import CParser as _Parser
except ImportError:  # pragma: no cover - PyYAML built without libyaml: the pure-Python parser
    from yaml.parser import Parser as _PyParser
    from yaml.reader import Reader
    from yaml.scanner import Scanner

    class _Parser(Reader, Scanner, _PyParser):  # type: ignore[no-redef]
        def __init__(self, stream: str) -> None:
            Reader.__init__(self, stream)
            Scanner.__init__(self)
            _PyParser.__init__(self)


__all__ = [
    "YamlInputError",
    "Document",
    "YamlValue",
    "read_text",
    "decode",
    "load_text",
    "line_of",
    "field_name",
    "MAX_BYTES",
    "MAX_DEPTH",
    "MAX_NODES",
    "MAX_INT",
]

#: files larger than this are refused (every file these readers take is a few kB)
MAX_BYTES = 1_000_000
#: mappings and lists nested deeper than this are refused (the protocol needs about 12)
MAX_DEPTH = 32
#: documents of more nodes (mappings, lists, keys and values) than this are refused: reading one
#: costs some microseconds, and a protocol has about a hundred (its longest list of values is
#: bounded lower, by rig.protocol.load.MAX_STEPS)
MAX_NODES = 50_000
#: integers beyond +-MAX_INT are refused (64 bits)
MAX_INT = 2**63 - 1

#: what a document may hold once read
YamlValue = Union[
    None,
    bool,
    int,
    float,
    str,
    datetime.date,
    datetime.datetime,
    list["YamlValue"],
    dict["YamlValue", "YamlValue"],
]

_PLAIN_TAGS = frozenset(
    f"tag:yaml.org,2002:{t}"
    for t in ("map", "seq", "str", "int", "float", "bool", "null", "timestamp", "merge")
)
_FLOAT_TAG = "tag:yaml.org,2002:float"
_INT_TAG = "tag:yaml.org,2002:int"
_STR_TAG = "tag:yaml.org,2002:str"
#: in a text value (after YAML's escapes): C0 controls but tab and line feed, DEL, C1 controls
_CONTROL = re.compile("[\x00-\x08\x0b-\x1f\x7f-\x9f]")
# what YAML 1.0-1.1 allows in a stream (PyYAML's reader refuses the rest as well)
_NOT_TEXT = re.compile("[^\x09\x0a\x0d\x20-\x7e\x85\xa0-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")
# text that a float() reader takes as a number with an exponent: 1e400 (YAML 1.1 keeps it text)
_EXPONENT_TEXT = re.compile(r"[-+]?(\d[\d_]*\.?[\d_]*|\.\d[\d_]*)[eE][-+]?\d+")
# a float of this form is finite without building it: no exponent, inf or nan, < 300 digits
_SURELY_FINITE = re.compile(r"[-+]?[0-9_]{0,150}\.[0-9_]{0,150}")
_SURELY_SMALL_INT = re.compile(r"[-+]?[0-9_]{1,18}")
_INT_DIGITS = 20  # more digits than any 64-bit integer has (bases 8-16 have fewer)


class YamlInputError(ValueError):
    """A file these readers refuse: `line` (1-based, or None), `field` (`a.b[0].c`, or "" for
    the whole document) and `message` (what is wrong and what is allowed)."""

    def __init__(self, message: str, line: int | None = None, field: str = "") -> None:
        self.message, self.line, self.field = message, line, field
        super().__init__(self.located(None))

    def located(self, file: str | Path | None) -> str:
        """`file:line: field: message`."""
        where = str(file) if file is not None else "<yaml>"
        if self.line is not None:
            where += f":{self.line}"
        return (
            f"{where}: {self.field}: {self.message}" if self.field else f"{where}: {self.message}"
        )


@dataclass(frozen=True)
class Document:
    """A document read: the data, and the composed node tree (for the lines of fields)."""

    data: YamlValue
    root: Node | None


# --------------------------------------------------------------------------------------------
# bytes -> text


def decode(raw: bytes, max_bytes: int = MAX_BYTES) -> str:
    """UTF-8 text of a file's bytes, or YamlInputError (too large, not UTF-8, binary)."""
    if len(raw) > max_bytes:
        raise YamlInputError(f"file is larger than {max_bytes} bytes (these files are a few kB)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise YamlInputError(
            f"not UTF-8 text (byte 0x{raw[e.start]:02X} at offset {e.start}): "
            f"a YAML file is UTF-8 text",
            raw[: e.start].count(b"\n") + 1,
        ) from None
    check_text(text)
    return text


def check_text(text: str) -> None:
    """YamlInputError at the first character that is not text (NUL, other control codes)."""
    m = _NOT_TEXT.search(text)
    if m is not None:
        line = text.count("\n", 0, m.start()) + 1
        col = m.start() - (text.rfind("\n", 0, m.start()) + 1) + 1
        raise YamlInputError(
            f"binary content: character U+{ord(m.group()):04X} at column {col} "
            f"is not text (only UTF-8 text, tabs and line breaks are allowed)",
            line,
        )


def read_text(path: str | Path, max_bytes: int = MAX_BYTES) -> str:
    """The file's text. OSError if it cannot be read (the caller names the file); YamlInputError
    if it is too large (at most max_bytes + 1 are read, so /dev/zero cannot fill the memory), not
    UTF-8 or binary."""
    with open(path, "rb") as f:
        raw = f.read(max_bytes + 1)
    return decode(raw, max_bytes)


# --------------------------------------------------------------------------------------------
# text -> document


def field_name(loc: Sequence[str | int]) -> str:
    """("sweeps", 0, "values") -> "sweeps[0].values"."""
    out = ""
    for item in loc:
        if isinstance(item, int):
            out += f"[{item}]"
        else:
            out += ("." if out else "") + str(item)
    return out


class _StrictLoader(Composer, _Parser, SafeConstructor, Resolver):
    """libyaml's (or PyYAML's) parser, PyYAML's composer with the checks of this module before
    every node, PyYAML's safe constructor."""

    def __init__(
        self, text: str, max_depth: int, max_nodes: int, allow_inf: frozenset[str]
    ) -> None:
        _Parser.__init__(self, text)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        Composer.__init__(self)
        self._max_depth = max_depth
        self._max_nodes = max_nodes
        self._nodes = 0
        self._allow_inf = allow_inf
        self._path: list[str | int] = []
        self._depth = 0

    def _fail(self, message: str, mark: yaml.Mark | None, loc: Sequence[str | int]) -> NoReturn:
        raise YamlInputError(
            message, mark.line + 1 if mark is not None else None, field_name(loc) or "(document)"
        )

    def compose_node(self, parent: Node | None, index: Node | int | None) -> Node:
        event = self.peek_event()
        if isinstance(index, int):  # an item of a list
            loc = [*self._path, index]
        elif isinstance(index, ScalarNode):  # the value of a key
            loc = [*self._path, index.value]
        elif isinstance(index, Node):  # the value of a complex key
            loc = [*self._path, "?"]
        else:  # the document, or a key
            loc = list(self._path)
        if isinstance(event, AliasEvent):
            self._fail(
                f"YAML alias *{event.anchor} is not allowed: write the value out (these "
                f"files are read without anchors and aliases)",
                event.start_mark,
                loc,
            )
        if event.anchor is not None:
            self._fail(
                f"YAML anchor &{event.anchor} is not allowed: write the value out where "
                f"it is used (these files are read without anchors and aliases)",
                event.start_mark,
                loc,
            )
        self._nodes += 1
        if self._nodes > self._max_nodes:
            self._fail(
                f"more than {self._max_nodes} values (keys, values and items of lists "
                f"together): at most {self._max_nodes} are allowed",
                event.start_mark,
                loc,
            )
        collection = isinstance(event, (MappingStartEvent, SequenceStartEvent))
        if collection and self._depth >= self._max_depth:
            self._fail(
                f"nested more than {self._max_depth} levels deep (mappings and lists "
                f"inside one another): at most {self._max_depth} are allowed",
                event.start_mark,
                loc,
            )
        outer = self._path
        self._path = loc
        self._depth += collection
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= collection
            self._path = outer
        if node.tag not in _PLAIN_TAGS:
            self._fail(
                f"YAML tag {node.tag.replace('tag:yaml.org,2002:', '!!')} is not allowed: "
                f"these files are read with a safe loader (plain mappings, lists, text, "
                f"numbers, true/false only)",
                node.start_mark,
                loc,
            )
        if isinstance(node, ScalarNode):
            self._check_scalar(node, loc)
        elif isinstance(node, MappingNode):
            self._check_keys(node, loc)
        return node

    def _check_scalar(self, node: ScalarNode, loc: list[str | int]) -> None:
        if node.tag == _INT_TAG:
            if _SURELY_SMALL_INT.fullmatch(node.value):  # most integers: within 64 bits
                return
            digits = node.value.lstrip("+-").replace("_", "")
            if len(digits) > _INT_DIGITS:
                self._fail(
                    f"integer {node.value[:24]}... is too large (at most {MAX_INT})",
                    node.start_mark,
                    loc,
                )
            value = self._construct(node, loc)
            if isinstance(value, int) and abs(value) > MAX_INT:
                self._fail(
                    f"integer {node.value} is too large (at most {MAX_INT})", node.start_mark, loc
                )
        elif node.tag == _FLOAT_TAG:
            if _SURELY_FINITE.fullmatch(node.value):  # most numbers: no need to build them here
                return
            value = self._construct(node, loc)
            if isinstance(value, float) and not math.isfinite(value):
                fld = field_name(loc)
                if not (value == math.inf and fld in self._allow_inf):
                    self._fail(
                        f"{node.value} is not a finite number: NaN and infinity are not "
                        f"allowed{' (only inf)' if fld in self._allow_inf else ''}; give a "
                        f"number between -1.0e+308 and 1.0e+308",
                        node.start_mark,
                        loc,
                    )
        elif node.tag == _STR_TAG and (m := _CONTROL.search(node.value)) is not None:
            # an escape in a quoted string ("\0", "\e]0;...\a"): a NUL breaks HDF5's strings, an
            # ESC sends a terminal sequence to the operator's terminal
            self._fail(
                f"character U+{ord(m.group()):04X} in a text value is a control character: "
                f"only printable text, tabs and line breaks are allowed",
                node.start_mark,
                loc,
            )
        elif node.tag != _STR_TAG:  # bool, null, timestamp: readable here
            self._construct(node, loc)
        elif (
            node.style in (None, "")  # plain, not quoted (libyaml says "")
            and _EXPONENT_TEXT.fullmatch(node.value.strip())
        ):
            try:
                big = not math.isfinite(float(node.value.replace("_", "")))
            except ValueError:
                big = False
            if big:
                self._fail(
                    f"{node.value} is not a finite number (it overflows a float): give a "
                    f"number between -1.0e+308 and 1.0e+308",
                    node.start_mark,
                    loc,
                )

    def _construct(self, node: ScalarNode, loc: list[str | int]) -> YamlValue:
        try:
            return self.construct_object(node)
        except (ValueError, OverflowError, yaml.YAMLError):
            self._fail(
                f"{node.value!r} is not a valid {node.tag.rsplit(':', 1)[-1]}", node.start_mark, loc
            )

    def _check_keys(self, node: MappingNode, loc: list[str | int]) -> None:
        seen: set[str] = set()
        for k, _v in node.value:
            if not isinstance(k, ScalarNode):
                continue
            if k.value in seen:
                self._fail(
                    f"key '{k.value}' appears twice in one mapping", k.start_mark, [*loc, k.value]
                )
            seen.add(k.value)


def load_text(
    text: str,
    *,
    max_depth: int = MAX_DEPTH,
    allow_inf: Sequence[str] = (),
    max_bytes: int = MAX_BYTES,
    max_nodes: int = MAX_NODES,
) -> Document:
    """Parse one YAML document with every check of this module. `allow_inf`: fields (as
    `field_name` writes them) where `.inf` is a legitimate value. YamlInputError otherwise."""
    if len(text) > max_bytes:
        raise YamlInputError(f"file is larger than {max_bytes} bytes (these files are a few kB)")
    check_text(text)
    loader = _StrictLoader(text, max_depth, max_nodes, frozenset(allow_inf))
    try:
        root = loader.get_single_node()
        data: YamlValue = loader.construct_document(root) if root is not None else None
    except yaml.YAMLError as e:
        raise _syntax_error(e, text) from None
    except (ValueError, OverflowError, TypeError) as e:
        if isinstance(e, YamlInputError):
            raise
        raise YamlInputError(f"a value cannot be read: {e}") from None
    finally:
        loader.dispose()
    return Document(data=data, root=root)


def line_of(root: Node | None, loc: Sequence[str | int]) -> int | None:
    """The line (1-based) of the deepest node of `loc` the document has (items that name no key
    or index of the node reached are skipped)."""
    if root is None:
        return None
    node = root
    line = node.start_mark.line + 1
    for item in loc:
        if isinstance(node, MappingNode) and isinstance(item, str):
            for k, v in node.value:
                if isinstance(k, ScalarNode) and k.value == item:
                    line, node = k.start_mark.line + 1, v
                    break
        elif isinstance(node, SequenceNode) and isinstance(item, int):
            if 0 <= item < len(node.value):
                node = node.value[item]
                line = node.start_mark.line + 1
    return line


def _syntax_error(e: yaml.YAMLError, text: str) -> YamlInputError:
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    line = mark.line + 1 if mark is not None else None
    problem = getattr(e, "problem", None) or str(e)
    context, cmark = getattr(e, "context", None), getattr(e, "context_mark", None)
    if "nesting depth" in problem:  # libyaml's own bound (1000), above ours
        problem = (
            f"nested too deep (mappings and lists inside one another): at most "
            f"{MAX_DEPTH} levels are allowed"
        )
        context = None
    fld = ""
    if context and cmark is not None and cmark is not mark:
        problem += f" ({context} that starts on line {cmark.line + 1})"
        fld = _key_near(text, cmark.line + 1)
    if not fld and line is not None:
        fld = _key_near(text, line)
    return YamlInputError(f"not valid YAML: {problem}", line, fld or "(YAML)")


def _key_near(text: str, line: int) -> str:
    """The YAML key on `line` or the nearest line above (for syntax errors)."""
    lines = text.splitlines()
    for i in range(min(line, len(lines)) - 1, -1, -1):
        m = re.match(r"^\s*(?:-\s+)?([A-Za-z_][\w-]*)\s*:", lines[i])
        if m:
            return m.group(1)
    return ""
