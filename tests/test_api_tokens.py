"""API tokens: the `token` command, hash-only storage, revocation and use counting."""

from __future__ import annotations

import hashlib
import json

from station.cli import main
from station.store import open_database
from station.store.tokens import authenticate, create_token, list_tokens, revoke_token


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_token_command_creates_lists_and_revokes(tmp_path, capsys):
    db_path = str(tmp_path / "station.db")
    code, out, _ = _run(capsys, "token", "create", "mes-line-3", "--db", db_path)
    assert code == 0
    secret = out.splitlines()[0]
    assert secret.startswith("srt_") and len(secret) > 40
    code, out, _ = _run(capsys, "token", "list", "--db", db_path, "--json")
    listed = json.loads(out)
    assert [t["name"] for t in listed] == ["mes-line-3"]
    assert secret not in out and listed[0]["revoked_at"] is None
    # Only the hash is stored: the secret is nowhere in the database file.
    raw = (tmp_path / "station.db").read_bytes()
    for wal in tmp_path.glob("station.db-wal"):
        raw += wal.read_bytes()
    assert secret.encode() not in raw
    db = open_database(db_path)
    stored = db.query_one("SELECT token_hash FROM api_tokens")["token_hash"]
    assert stored == hashlib.sha256(secret.encode()).hexdigest()
    assert authenticate(db, secret) is not None
    code, out, _ = _run(capsys, "token", "revoke", "mes-line-3", "--db", db_path)
    assert code == 0 and "revoked" in out
    assert authenticate(db, secret) is None  # at once, no cache
    db.close()
    code, _, err = _run(capsys, "token", "revoke", "nobody", "--db", db_path)
    assert code == 2 and "no API token 'nobody'" in err and "Traceback" not in err


def test_ambiguous_name_asks_for_the_id(tmp_path, capsys):
    db_path = str(tmp_path / "station.db")
    db = open_database(db_path)
    create_token(db, "mes")
    create_token(db, "mes")
    db.close()
    code, _, err = _run(capsys, "token", "revoke", "mes", "--db", db_path)
    assert code == 2 and "give the id" in err


def test_uses_are_counted_and_wrong_secrets_count_nothing(tmp_path):
    db = open_database(tmp_path / "station.db")
    token, secret = create_token(db, "mes")
    for _ in range(4):
        assert authenticate(db, secret).id == token.id
    assert authenticate(db, secret + "x") is None
    assert authenticate(db, "not-even-prefixed") is None
    (t,) = list_tokens(db)
    assert t.use_count == 4 and t.last_used_at is not None
    revoked = revoke_token(db, token.id)
    assert revoke_token(db, token.id).revoked_at == revoked.revoked_at  # idempotent
    assert authenticate(db, secret) is None
    assert list_tokens(db)[0].use_count == 4
    db.close()


def test_a_missing_database_directory_is_a_one_line_error(tmp_path, capsys):
    code, _, err = _run(capsys, "token", "list", "--db", str(tmp_path / "nope" / "s.db"))
    assert code == 2 and "does not exist" in err
