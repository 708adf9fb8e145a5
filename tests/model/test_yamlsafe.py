"""The strict YAML reader (model/yamlsafe.py): each refusal names the line and the field, none
raises anything but YamlInputError, and every file the package ships reads as PyYAML reads it."""

from __future__ import annotations

import inspect
import os
from pathlib import Path

import pytest
import yaml

from model import yamlsafe as Y

REPO = Path(__file__).resolve().parents[2]

# a billion-laughs document of about 1 kB: 9^9 strings once expanded
LAUGHS = 'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n' + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 9)}]\n" for i in range(8)
)


def refused(text: str, **kw) -> Y.YamlInputError:
    with pytest.raises(Y.YamlInputError) as e:
        Y.load_text(text, **kw)
    return e.value


def test_billion_laughs_refused_at_the_first_anchor():
    assert len(LAUGHS) < 1200
    e = refused(LAUGHS)
    assert e.line == 1 and e.field == "a" and "anchor &a" in e.message


@pytest.mark.parametrize(
    "text, field, line",
    [
        ("x: 1\ny: *a\n", "y", 2),  # an alias alone (undefined, but refused first)
        ("x:\n  - &k 1\n  - 2\n", "x[0]", 2),  # an anchor on a scalar in a list
        ("base: &b {a: 1}\nother: {<<: *b}\n", "base", 1),  # a merge needs an alias: refused
    ],
)
def test_anchors_and_aliases_refused(text, field, line):
    e = refused(text)
    assert (e.field, e.line) == (field, line)
    assert "not allowed" in e.message


@pytest.mark.parametrize("depth", [33, 100, 5000, 200_000])
def test_flow_nesting_bounded(depth):
    e = refused("x: " + "[" * depth + "]" * depth + "\n")
    assert e.line == 1 and f"at most {Y.MAX_DEPTH}" in e.message


def test_block_nesting_bounded_and_32_levels_allowed():
    def nest(n: int) -> str:  # n mappings inside one another, in block style
        return "".join("  " * i + "k:\n" for i in range(n - 1)) + "  " * (n - 1) + "k: 1\n"

    assert Y.load_text(nest(Y.MAX_DEPTH)).data is not None
    e = refused(nest(Y.MAX_DEPTH + 1))
    assert e.field == ".".join(["k"] * Y.MAX_DEPTH) and e.line == Y.MAX_DEPTH + 1


@pytest.mark.parametrize(
    "text, field",
    [
        ("a:\n  b: .nan\n", "a.b"),
        ("a: [1, .inf]\n", "a[1]"),
        ("a: -.inf\n", "a"),
        ("a: 1.0e+400\n", "a"),
        ("a: 1e400\n", "a"),
        ("a: !!float nan\n", "a"),
        ("a: [{b: -1.0e+999}]\n", "a[0].b"),
    ],
)
def test_non_finite_numbers_refused(text, field):
    e = refused(text)
    assert e.field == field and "not a finite number" in e.message


def test_inf_only_where_allowed():
    assert Y.load_text("g: {ohm: .inf}\n", allow_inf=("g.ohm",)).data == {
        "g": {"ohm": float("inf")}
    }
    for text in ("g: {ohm: .nan}\n", "g: {ohm: -.inf}\n", "g: {other: .inf}\n"):
        refused(text, allow_inf=("g.ohm",))


def test_quoted_and_ordinary_numbers_pass():
    d = Y.load_text('a: "1e400"\nb: 1e3\nc: 1.0e+308\nd: -0.0\ne: 9223372036854775807\n').data
    assert d == {"a": "1e400", "b": "1e3", "c": 1.0e308, "d": 0.0, "e": 2**63 - 1}


@pytest.mark.parametrize(
    "text", ["a: 9223372036854775808\n", "a: " + "9" * 5000 + "\n", "a: 0x" + "f" * 17 + "\n"]
)
def test_integers_bounded_to_64_bits(text):
    assert "too large" in refused(text).message


@pytest.mark.parametrize(
    "text, words",
    [
        ("a: !!python/object/apply:os.system ['true']\n", ["!!python/object/apply:os.system"]),
        ("a: !!binary aGk=\n", ["!!binary"]),
        ("a: !!set {x}\n", ["!!set"]),
        ("a: !custom 1\n", ["!custom"]),
    ],
)
def test_tags_refused(text, words):
    e = refused(text)
    assert e.field == "a" and all(w in e.message for w in words)


def test_duplicate_key_named_at_its_second_line():
    e = refused("a: 1\nb:\n  c: 1\n  c: 2\n")
    assert (e.field, e.line) == ("b.c", 4) and "twice" in e.message


@pytest.mark.parametrize("text, field", [("a: 2024-13-45\n", "a"), ("a: [!!int abc]\n", "a[0]")])
def test_unreadable_scalars_refused_with_field(text, field):
    assert refused(text).field == field


def test_syntax_error_names_line():
    e = refused("a: [1, 2\nb: 3\n")
    assert e.line == 2 and e.message.startswith("not valid YAML")


def test_second_document_refused():
    assert "not valid YAML" in refused("a: 1\n---\nb: 2\n").message


def test_random_bytes_refused():
    raw = os.urandom(4096)
    with pytest.raises(Y.YamlInputError) as e:
        Y.decode(b"a: 1\n" + b"\xff" + raw)
    assert e.value.line == 2 and "not UTF-8" in e.value.message


@pytest.mark.parametrize("char", ["\x00", "\x07", "\x1b", "\x7f", "\ufffe"])
def test_control_characters_refused(char):
    e = refused(f"a: 1\nb: x{char}y\n")
    assert e.line == 2 and "binary content" in e.message


@pytest.mark.parametrize(
    "text, field",
    [
        ('name: "bench\\0two"\n', "name"),  # a NUL: HDF5's strings refuse it mid-run
        ('a: 1\ndescription: "x\\e]0;title\\a y"\n', "description"),  # OSC title sequence
        ('operator: "\\x9b2J"\n', "operator"),  # C1 CSI: clears a terminal too
        ('steps: ["ok", "x\\ry"]\n', "steps[1]"),  # a carriage return overwrites the line
        ('"k\\x1bey": 1\n', "(document)"),  # a key is text too
    ],
)
def test_control_characters_from_escapes_refused_with_field(text, field):
    e = refused(text)
    assert "control character" in e.message and e.field == field, e


def test_tabs_and_line_breaks_from_escapes_pass():
    assert Y.load_text('a: "x\\ty\\nz"\n').data == {"a": "x\ty\nz"}


def test_size_bounded_and_only_that_much_read(tmp_path):
    f = tmp_path / "big.yaml"
    f.write_bytes(b"# " + b"x" * 2000 + b"\n")
    with pytest.raises(Y.YamlInputError, match="larger than 1000 bytes"):
        Y.read_text(f, max_bytes=1000)
    # a device that never ends: read_text stops after max_bytes + 1 (no hang, no memory filled)
    with pytest.raises(Y.YamlInputError):
        Y.read_text("/dev/zero", max_bytes=1000)


def test_line_of_and_field_name():
    doc = Y.load_text("a:\n  - x: 1\n  - y: 2\n")
    assert Y.line_of(doc.root, ("a", 1, "y")) == 3
    assert Y.line_of(doc.root, ("a", 1, "nope")) == 3  # as deep as the document goes
    assert Y.field_name(("a", 1, "y")) == "a[1].y"


SHIPPED = sorted(
    [
        *REPO.glob("protocols/*.yaml"),
        REPO / "drivers" / "simulated_rig.yaml",
        REPO / "model" / "parameters.yaml",
    ]
)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_file_reads_as_pyyaml_reads_it(path):
    text = path.read_text()
    allow = ("generator.load_ohm",)
    assert Y.load_text(Y.read_text(path), allow_inf=allow).data == yaml.safe_load(text)


def test_node_count_bounded():
    # the count and its bound with a bound of 300 (the 50 000 of MAX_NODES took 2 CPU s to
    # parse twice), and MAX_NODES the bound every caller gets
    n = 300
    ok = "x: [" + ", ".join(["1"] * (n - 3)) + "]\n"  # the mapping, its key, the list
    assert len(Y.load_text(ok, max_nodes=n).data["x"]) == n - 3
    e = refused("y: 0\nx: [" + ", ".join(["1"] * (n - 3)) + "]\n", max_nodes=n)
    assert e.field.startswith("x[") and f"at most {n}" in e.message
    assert inspect.signature(Y.load_text).parameters["max_nodes"].default == Y.MAX_NODES
