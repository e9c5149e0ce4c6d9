"""`srt-station db upgrade|status|export|reprocess` in-process on real SQLite files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from station.cli import main


def test_upgrade_then_status(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "s.db"
    assert main(["db", "status", "--db", str(db)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["db", "upgrade", "--db", str(db), "--json"]) == 0
    up = json.loads(capsys.readouterr().out)
    assert up["applied"][0] == 1 and up["schema_version"] == up["applied"][-1]
    assert main(["db", "upgrade", "--db", str(db)]) == 0
    assert "up to date" in capsys.readouterr().out
    assert main(["db", "status", "--db", str(db), "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["pending"] == [] and not st["newer_than_code"]


def test_export_and_reprocess_name_a_missing_run(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "s.db"
    main(["db", "upgrade", "--db", str(db)])
    capsys.readouterr()
    assert main(["db", "export", "7", "--db", str(db), "--out", str(tmp_path / "x.npz")]) == 2
    assert "there is no run 7" in capsys.readouterr().err
    assert main(["db", "reprocess", "7", "--db", str(db)]) == 2
    assert "there is no run 7" in capsys.readouterr().err
