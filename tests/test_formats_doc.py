"""docs/formats.md and the code say the same thing (issue 26).

The document is what users and integrators rely on: the command line (section 5), the
configuration and profile keys (sections 8 and 9), the problem kinds of the REST API
(section 6). Its tables are parsed here, as tests/test_fixture_map_doc.py parses the
register map, and compared with the parsers, the loaders' tables of keys and the API's
problem registry, so that adding an option, a key or a problem kind without documenting
it (or documenting one that does not exist) fails. The documented JSON outputs and exit
codes are checked against real runs in tests/test_formats_outputs.py.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from station import config
from station.cli import build_parser

DOC = Path(__file__).resolve().parents[1] / "docs" / "formats.md"


@dataclasses.dataclass
class Table:
    section: str  # "5", "8", ... of the "## N." heading above it
    heading: str  # the nearest heading above it, without the #s
    header: list[str]
    rows: list[dict[str, str]]


def tables() -> list[Table]:
    """Every table of the document, with the section and heading it stands under."""
    out: list[Table] = []
    section = heading = ""
    lines = DOC.read_text().splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
            if m := re.match(r"## (\d+)[a-z]?\.", line):
                section = m.group(1)
        elif line.startswith("|") and i + 1 < len(lines) and re.match(r"^\|[-| ]+\|$",
                                                                      lines[i + 1]):
            header = cells(line)
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                row = cells(lines[i])
                assert len(row) == len(header), f"{heading}: bad row {lines[i]!r}"
                rows.append(dict(zip(header, row, strict=True)))
                i += 1
            out.append(Table(section, heading, header, rows))
            continue
        i += 1
    return out


def cells(line: str) -> list[str]:
    parts = re.split(r"(?<!\\)\|", line.strip())[1:-1]
    return [p.strip().replace("\\|", "|") for p in parts]


def rows_of(section: str, header: list[str]) -> list[tuple[str, dict[str, str]]]:
    """(heading, row) of every table of `section` with this header."""
    return [(t.heading, r) for t in tables() if t.section == section and t.header == header
            for r in t.rows]


MISSING = object()


def doc_value(cell: str) -> Any:
    """A default as the document writes it: `required`, `none`, a TOML value (number,
    `""`, `[]`, an inline table) or a bare word (a string)."""
    text = cell.strip("`")
    if text == "required":
        return MISSING
    if text == "none":
        return None
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


# -- sections 8 and 9: the station config and product profiles ------------------------

KEY_CELL = re.compile(r"^`\[\[?([\w.]+)\]\]?(?: (\w+))?`$")


def documented_keys(section: str) -> dict[tuple[str, str], str]:
    """{(table, key): default cell} of the key tables of a section; key "" for a row
    that documents a whole table (`[imu]`, `[[slots]]`)."""
    out: dict[tuple[str, str], str] = {}
    for heading, row in rows_of(section, ["key", "default", "meaning"]):
        m = KEY_CELL.match(row["key"])
        assert m, f"{heading}: key cell {row['key']!r} is not `[table] key`"
        key = (m.group(1), m.group(2) or "")
        assert key not in out, f"{row['key']} documented twice"
        out[key] = row["default"]
    return out


def code_keys(keys: dict[str, tuple[str, ...]]) -> set[tuple[str, str]]:
    return {(table, k) for table, names in keys.items() if table for k in names}


def test_station_config_keys_are_documented() -> None:
    from station.fixture.settings import FixtureSettings
    from station.imu.settings import ImuSettings

    doc = documented_keys("8")
    want = code_keys(config.STATION_KEYS)
    want |= {("imu", f.name) for f in dataclasses.fields(ImuSettings)}
    want |= {("fixture", f.name) for f in dataclasses.fields(FixtureSettings)}
    got = {k for k in doc if k[1]}
    assert got == want, (f"documented only: {sorted(got - want)}; "
                         f"accepted but not documented: {sorted(want - got)}")
    tables_named = {t.split(".")[0] for t, _ in doc}
    assert tables_named == set(config.STATION_KEYS[""])


def test_profile_keys_are_documented() -> None:
    doc = documented_keys("9")
    want = code_keys(config.PROFILE_KEYS)
    got = {k for k in doc if k[1]}
    # A key that holds a table is documented by the keys of that table.
    holders = {tuple(t.split(".")[:2]) for t in config.PROFILE_KEYS if "." in t}
    assert got == want - holders, (f"documented only: {sorted(got - want)}; accepted but "
                                   f"not documented: {sorted(want - holders - got)}")
    assert {t.split(".")[0] for t, _ in doc} == set(config.PROFILE_KEYS[""])


@pytest.mark.parametrize("table", ["imu", "fixture"])
def test_device_settings_defaults_are_the_documented_ones(table: str) -> None:
    from station.fixture.settings import FixtureSettings
    from station.imu.settings import ImuSettings

    cls = ImuSettings if table == "imu" else FixtureSettings
    doc = documented_keys("8")
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else MISSING)
        assert doc_value(doc[(table, f.name)]) == default, f"[{table}] {f.name}"


def test_profile_and_station_defaults_are_the_documented_ones(tmp_path: Path) -> None:
    """The defaults of the scalar keys, read back from a profile and a config that give
    only what is required."""
    p = config.profile_from_dict({"profile": {"name": "x", "version": 1},
                                  "sequences": {"order": ["1"]}})
    doc = documented_keys("9")
    read = {("sequences", "optimise_schedule"): p.optimise_schedule,
            ("motion", "rate_dps"): p.rate_dps, ("motion", "acc_dps2"): p.acc_dps2,
            ("motion", "travel_rate_dps"): p.travel_rate_dps,
            ("motion", "travel_acc_dps2"): p.travel_acc_dps2,
            ("motion", "settle_s"): p.settle_s, ("windows", "length_s"): p.window_s,
            ("windows", "averaging"): p.averaging,
            ("stillness", "window_s"): p.still_window_s,
            ("stillness", "max_rate_dps"): p.still_gyro_dps,
            ("stillness", "max_accel_std_mps2"): p.still_accel_mps2,
            ("stillness", "timeout_s"): p.still_timeout_s,
            ("retries", "max_attempts"): p.max_attempts,
            ("processing", "iterations"): p.iterations,
            ("processing", "g_sensitivity"): p.processing.g_sensitivity,
            ("processing", "gyro_bias"): p.processing.gyro_bias,
            ("processing", "birge"): p.processing.birge,
            ("limits", "residual_rms_max_mps2"): p.residual_rms_max_mps2,
            ("limits", "inconsistent_fit"): p.inconsistent_fit,
            ("verification", "enabled"): p.verification}
    for key, value in read.items():
        assert doc_value(doc[key]) == value, key
    c = config.station_config_from_dict(
        {"station": {"name": "s"}, "site": {"latitude_deg": 45.0}, "imu": {"port": "x"},
         "fixture": {}}, base_dir=tmp_path)
    doc = documented_keys("8")
    read = {("station", "database"): str(c.database.relative_to(tmp_path)),
            ("site", "height_m"): c.site.height_m,
            ("site", "fixture_heading_deg"): c.site.fixture_heading_deg,
            ("site", "gravity_mps2"): c.site.gravity_mps2, ("mes", "url"): c.mes_url,
            ("fleet", "url"): c.fleet_url, ("web", "host"): c.web_host,
            ("web", "port"): c.web_port, ("web", "behind_tls"): c.web_behind_tls,
            ("web", "trusted_proxies"): list(c.web_trusted_proxies)}
    for key, value in read.items():
        assert doc_value(doc[key]) == value, key
    assert c.profile == config.DEFAULT_PROFILE
    assert doc[("station", "profile")] == "profiles/default.toml"


# -- section 5: the command line -------------------------------------------------------


def commands() -> dict[str, argparse.ArgumentParser]:
    """Every command that takes options, by its words (`db upgrade`), from the parsers."""
    out: dict[str, argparse.ArgumentParser] = {}

    def walk(p: argparse.ArgumentParser, path: list[str]) -> None:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out[" ".join(path)] = p
        for s in subs:
            for name, child in s.choices.items():
                walk(child, [*path, name])

    walk(build_parser(None), [])
    return out


def option_name(a: argparse.Action) -> str:
    """How the document names an option: its long form, or a positional's metavar."""
    if a.option_strings:
        return a.option_strings[-1]
    return (a.metavar or a.dest).upper()


def options(p: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in p._actions
            if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)]


def documented_options() -> dict[str, dict[str, dict[str, str]]]:
    """{command: {option: row}} from the option tables of section 5, each under a
    heading that is the command's words."""
    out: dict[str, dict[str, dict[str, str]]] = {}
    for heading, row in rows_of("5", ["option", "default", "meaning"]):
        m = re.match(r"^`([^`]+)`$", row["option"])
        assert m, f"{heading}: option cell {row['option']!r} is not one `--option ARG`"
        name = m.group(1).split()[0]
        assert name not in out.setdefault(heading, {}), f"{heading}: {name} twice"
        out[heading][name] = row
    return out


def default_matches(a: argparse.Action, cell: str) -> bool:
    """The default column against the parser's default: `required`, `off` for a switch,
    the value itself (its first word), or anything for None (the text says what the
    command falls back to, e.g. "the config's, else var/station.db")."""
    first = cell.split(" ")[0].strip("`,") if cell else ""
    if a.required:
        return cell == "required"
    if isinstance(a, argparse._StoreTrueAction):
        return cell == "off"
    if a.default is None:
        return cell not in ("", "required", "off")
    if a.default == []:
        return cell == "none"
    if isinstance(a.default, bool | str):
        return first == str(a.default)
    try:
        return float(first) == float(a.default)
    except ValueError:
        return False


def test_every_command_is_documented() -> None:
    assert set(documented_options()) == set(commands())


@pytest.mark.parametrize("command", sorted(commands()))
def test_options_and_defaults_of_each_command_are_documented(command: str) -> None:
    doc = documented_options()[command]
    parser = commands()[command]
    names = [option_name(a) for a in options(parser)]
    assert sorted(doc) == sorted(names), (
        f"{command}: documented only {sorted(set(doc) - set(names))}, "
        f"not documented {sorted(set(names) - set(doc))}")
    for a in options(parser):
        row = doc[option_name(a)]
        assert default_matches(a, row["default"]), (
            f"{command} {option_name(a)}: the parser's default is {a.default!r}, the "
            f"document says {row['default']!r}")
        for choice in a.choices or ():  # every choice is named in its row
            text = row["option"] + " " + row["meaning"]
            assert re.search(rf"(?<![\w-]){re.escape(str(choice))}(?![\w-])", text), (
                f"{command} {option_name(a)}: choice {choice!r} is not documented")


# -- section 6: the problem kinds ------------------------------------------------------

PACKAGES = [Path(__file__).resolve().parents[1] / name for name in ("app", "fleet")]
KIND = re.compile(r"^[a-z]+(-[a-z]+)*$")
#: The kind of an error whose status no problem names (PROBLEM_KINDS.get(status, "error")).
FALLBACK_KIND = "error"


def problem_kinds_in_code() -> dict[str, set[int]]:
    """{kind: statuses} of every problem the servers can answer, read from their source
    wherever it is written: a problem made as `X(status, "kind", ...)`, a class with
    `status` and `kind` attributes (the push refusals), a {status: "kind"} table (the
    kinds of errors outside the API's routes)."""
    found: dict[str, set[int]] = {}

    def status_kind(status: ast.expr, kind: ast.expr) -> None:
        if (isinstance(status, ast.Constant) and isinstance(status.value, int)
                and 400 <= status.value < 600 and isinstance(kind, ast.Constant)
                and isinstance(kind.value, str) and KIND.match(kind.value)):
            found.setdefault(kind.value, set()).add(status.value)

    trees = [ast.parse(source.read_text()) for package in PACKAGES
             for source in sorted(package.rglob("*.py"))]
    # The error classes' own statuses, inherited down the tree (`Forbidden` is 403), so a
    # raise that names a more precise kind (`Forbidden(msg, kind="wrong-scope")`) counts.
    own: dict[str, tuple[str | None, ast.expr | None]] = {}
    for tree in trees:
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                attrs = {t.id: s.value for s in node.body if isinstance(s, ast.Assign)
                         for t in s.targets if isinstance(t, ast.Name)}
                base = node.bases[0].id if node.bases and isinstance(
                    node.bases[0], ast.Name) else None
                own[node.name] = (base, attrs.get("status"))

    def class_status(name: str) -> ast.expr | None:
        while name in own:
            base, status = own[name]
            if status is not None:
                return status
            name = base or ""
        return None

    for tree in trees:
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                if len(node.args) >= 2:
                    status_kind(node.args[0], node.args[1])
                kinds = [k.value for k in node.keywords if k.arg == "kind"]
                if kinds and isinstance(node.func, ast.Name):
                    statuses = [k.value for k in node.keywords if k.arg == "status"]
                    status = statuses[0] if statuses else class_status(node.func.id)
                    if status is not None:
                        status_kind(status, kinds[0])
            elif isinstance(node, ast.ClassDef):
                attrs = {t.id: s.value for s in node.body if isinstance(s, ast.Assign)
                         for t in s.targets if isinstance(t, ast.Name)}
                if "kind" in attrs:
                    status = attrs.get("status") or class_status(node.name)
                    if status is not None:
                        status_kind(status, attrs["kind"])
                elif isinstance(node, ast.Dict) and len(node.keys) > 3:
                    for k, v in zip(node.keys, node.values, strict=True):
                        if k is not None:
                            status_kind(k, v)
    return found


def test_problem_kinds_are_the_documented_ones() -> None:
    doc = {}
    for _heading, row in rows_of("6", ["kind", "status", "when"]):
        kind = row["kind"].strip("`")
        assert kind not in doc, f"{kind} documented twice"
        doc[kind] = row["status"]
    code = problem_kinds_in_code()
    assert len(code) > 15  # the scan finds them
    assert set(doc) == set(code) | {FALLBACK_KIND}, (
        f"documented only: {sorted(set(doc) - set(code) - {FALLBACK_KIND})}; answered but "
        f"not documented: {sorted(set(code) - set(doc))}")
    for kind, statuses in code.items():
        assert {int(s) for s in doc[kind].split(", ")} == statuses, kind


# -- README: what the PDF certificates need --------------------------------------------


def test_the_pdf_packages_are_the_same_everywhere() -> None:
    """`make setup` installs them; README and the station's own hint name the same."""
    from app.presenters.pdf import INSTALL_HINT

    root = Path(__file__).resolve().parents[1]
    makefile = (root / "Makefile").read_text()
    packages = re.search(r"^PDF_LIBS := (.*)$", makefile, re.M).group(1).split()  # type: ignore[union-attr]
    readme = " ".join((root / "README.md").read_text().split())
    for name in packages:
        assert name in readme and name in INSTALL_HINT, name
