"""docs/fixture-register-map.md and station/fixture/registers.py say the same thing.

The document is what an integrator implements; the module is what the station runs. The
tables of the document are parsed here (plain markdown tables under their headings) and
compared with the module's constants, so a change to one without the other fails.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest

from station.fixture import registers as R

DOC = Path(__file__).resolve().parents[1] / "docs" / "fixture-register-map.md"


def tables() -> dict[str, list[dict[str, str]]]:
    """Every table of the document, keyed by the heading above it, as rows of
    {column header: cell}."""
    out: dict[str, list[dict[str, str]]] = {}
    heading = ""
    lines = DOC.read_text().splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        elif line.startswith("|") and i + 1 < len(lines) and re.match(r"^\|[-| ]+\|$",
                                                                      lines[i + 1]):
            header = _cells(line)
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                cells = _cells(lines[i])
                assert len(cells) == len(header), f"{heading}: bad row {lines[i]!r}"
                rows.append(dict(zip(header, cells, strict=True)))
                i += 1
            assert heading not in out, f"two tables under {heading!r}"
            out[heading] = rows
            continue
        i += 1
    return out


def _cells(line: str) -> list[str]:
    parts = re.split(r"(?<!\\)\|", line.strip())[1:-1]
    return [p.strip().replace("\\|", "|") for p in parts]


@pytest.fixture(scope="module")
def doc() -> dict[str, list[dict[str, str]]]:
    return tables()


def _offset(cell: str) -> int:
    assert cell.startswith("+"), cell
    return int(cell[1:])


@pytest.mark.parametrize(("heading", "specs"), [
    ("2.1 Axis block", R.AXIS_REGISTERS), ("2.2 Global block", R.GLOBAL_REGISTERS),
])
def test_register_tables_match_the_code(doc, heading, specs) -> None:
    rows = doc[heading]
    got = [(_offset(r["offset"]), r["register"], r["type"], r["access"], r["units"],
            r["map"]) for r in rows]
    want = [(s.offset, s.name, s.kind, s.access, s.units,
             "mandatory" if s.required else "optional") for s in specs]
    assert got == want
    enum = R.AxisReg if specs is R.AXIS_REGISTERS else R.GlobalReg
    assert {s.name: s.offset for s in specs} == {e.name: int(e) for e in enum}
    for s in specs:  # f32 registers take two addresses; nothing overlaps
        assert (s.kind == "f32") == (s.name in {"TARGET_POS", "TARGET_VEL", "ACCEL", "DECEL",
                                                "ACT_POS", "ACT_VEL", "POS_ERR"})
    spans = sorted((s.offset, s.offset + (2 if s.kind == "f32" else 1)) for s in specs)
    assert all(a[1] <= b[0] for a, b in itertools.pairwise(spans))


def test_spans_the_client_reads_cover_the_documented_registers() -> None:
    mandatory = [s for s in R.AXIS_REGISTERS if s.required and s.access == "R"]
    lo, hi = R.AXIS_MINIMAL_STATUS_SPAN
    assert {s.offset for s in mandatory} <= set(range(lo, hi))
    lo, hi = R.AXIS_STATUS_SPAN
    assert {s.offset for s in R.AXIS_REGISTERS if s.access == "R"} <= set(range(lo, hi))
    assert (0, len(R.GLOBAL_REGISTERS)) == R.GLOBAL_SPAN


@pytest.mark.parametrize(("heading", "flag", "key"), [
    ("3.1 CONTROL bits", R.ControlBit, "bit"), ("3.3 STATUS bits", R.StatusBit, "bit"),
    ("3.4 ESTOP_STATUS bits", R.EstopBit, "bit"),
])
def test_bit_tables_match_the_code(doc, heading, flag, key) -> None:
    got = {int(r[key]): r["name"] for r in doc[heading]}
    assert got == {int(m).bit_length() - 1: m.name for m in flag}


def test_mode_values_match_the_code(doc) -> None:
    assert {int(r["value"]): r["name"] for r in doc["3.2 MODE values"]} == {
        int(m): m.name for m in R.Mode}


@pytest.mark.parametrize(("heading", "texts"), [
    ("5. Fault codes (FAULT_CODE)", R.FAULT_TEXT), ("6. Reject codes (CMD_REJECT_CODE)",
                                                    R.REJECT_TEXT),
])
def test_code_tables_match_the_code(doc, heading, texts) -> None:
    got = {int(r["code"]): (r["meaning"], r["what the station tells the operator"])
           for r in doc[heading]}
    assert got == texts
    # The vendor range the document promises is the one the code reports verbatim.
    assert f"from {R.VENDOR_CODES_FROM} on" in DOC.read_text()
    vendor = R.fault_text(R.VENDOR_CODES_FROM + 234)[0]
    assert vendor == f"vendor fault code {R.VENDOR_CODES_FROM + 234}"


def test_function_codes_and_constants_match_the_code(doc) -> None:
    assert {int(r["function"]): r["use"] for r in doc["1. Link"]} == R.FUNCTION_CODES
    consts = {r["constant"]: int(r["value"], 0) for r in doc["2.3 Identity constants"]}
    assert consts == {"DEVICE_ID": R.DEVICE_ID, "MAP_VERSION": R.MAP_VERSION,
                      "GLOBAL_BASE": R.GLOBAL_BASE,
                      "INNER_BASE": R.DEFAULT_AXIS_BASES["inner"],
                      "OUTER_BASE": R.DEFAULT_AXIS_BASES["outer"]}
    layout = {r["block"]: int(r["base address"], 0) for r in doc["2. Layout"]}
    assert layout == {"inner axis": 0x000, "outer axis": 0x040, "global": R.GLOBAL_BASE}



def test_the_commissioning_items_are_the_ones_fixture_check_runs(doc) -> None:
    from station.fixture.check import FixtureCheck

    items = [r["item"] for r in doc["8. Commissioning: `srt-station fixture check`"]]
    assert items == list(FixtureCheck.ITEMS)
