"""`srt-station user ...` and `srt-station serve --sim` as a user runs them (subprocesses)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from station.store import open_database
from station.store import users as store_users

STATION = [sys.executable, "-m", "station.cli"]
ROOT = Path(__file__).resolve().parent.parent


def run(args: list[str], stdin: str = "") -> subprocess.CompletedProcess:
    return subprocess.run([*STATION, *args], input=stdin, capture_output=True, text=True,
                          cwd=ROOT, timeout=60)


def test_user_add_reads_password_from_stdin(tmp_path):
    db = tmp_path / "s.db"
    r = run(["user", "add", "olga", "--role", "operator", "--db", str(db)], "operator-pw\n")
    assert r.returncode == 0, r.stderr
    assert "added operator olga" in r.stdout
    assert "operator-pw" not in r.stdout + r.stderr
    with open_database(db) as d, d.read() as conn:
        assert store_users.authenticate(conn, "olga", "operator-pw") is not None
        assert store_users.list_audit(conn)[0].action == "user.create"
    r = run(["user", "list", "--db", str(db)])
    assert re.search(r"olga\s+operator\s+enabled", r.stdout)


@pytest.mark.parametrize(("args", "stdin", "message"), [
    (["user", "add", "olga", "--role", "operator"], "short\n", "password is too short"),
    (["user", "add", "olga", "--role", "operator"], "", "no password on stdin"),
    (["user", "passwd", "nobody"], "long-enough-pw\n", "no user named 'nobody'"),
])
def test_user_errors_are_one_line(tmp_path, args, stdin, message):
    r = run([*args, "--db", str(tmp_path / "s.db")], stdin)
    assert r.returncode == 2
    assert message in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_user_add_refuses_a_taken_name(tmp_path):
    db = str(tmp_path / "s.db")
    run(["user", "add", "olga", "--role", "operator", "--db", db], "operator-pw\n")
    r = run(["user", "add", "olga", "--role", "admin", "--db", db], "operator-pw\n")
    assert r.returncode == 2 and "already exists" in r.stderr


@pytest.mark.slow
def test_serve_sim_creates_first_admin_and_serves(tmp_path):
    db = tmp_path / "var" / "station.db"
    env = dict(os.environ, SRT_ADMIN_PASSWORD="first-admin-pw")
    proc = subprocess.Popen(
        [*STATION, "serve", "--sim", "--port", "0", "--db", str(db), "--speed", "5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        lines = []
        deadline = time.monotonic() + 60
        url = None
        while time.monotonic() < deadline and url is None:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"SRT station at (http://127\.0\.0\.1:\d+/)", line)
            url = m.group(1) if m else None
        assert url, "".join(lines) + proc.stderr.read() if proc.poll() is not None else lines
        lines.append(proc.stdout.readline())
        # The password the user chose is never printed; they know it.
        assert "user 'admin', password from $SRT_ADMIN_PASSWORD" in "".join(lines)
        assert "first-admin-pw" not in "".join(lines)
        with httpx.Client(base_url=url, timeout=10) as c:
            assert c.get("/", follow_redirects=False).headers["location"].startswith("/login")
            c.get("/login")
            r = c.post("/login", data={"username": "admin", "password": "first-admin-pw",
                                       "csrf_token": c.cookies.get("srt_login_csrf")},
                       follow_redirects=True)
            assert r.status_code == 200 and "Scan or type the serial number" in r.text
    finally:
        proc.send_signal(signal.SIGINT)
        # communicate() drains both pipes: a server blocked writing to a full stderr pipe
        # could never exit (what made this test hang now and then).
        try:
            _, stderr = proc.communicate(timeout=60)  # a bound, not a speed target
        except subprocess.TimeoutExpired:
            proc.kill()
            _, stderr = proc.communicate()
    # Ctrl-C: the server shuts down, the station stops, the exit code says "interrupted".
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "first-admin-pw" not in stderr
    # A second start finds the admin and creates none.
    with open_database(db) as d:
        assert d.query_one("SELECT count(*) FROM users")[0] == 1


def test_serve_on_a_network_address_warns_about_clear_text(tmp_path):
    proc = subprocess.Popen(
        [*STATION, "serve", "--sim", "--host", "0.0.0.0", "--port", "0",
         "--db", str(tmp_path / "s.db"), "--speed", "5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any("Stop with Ctrl-C" in x for x in lines):
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, stderr = proc.communicate()
    text = "".join(lines)
    assert "warning: listening on 0.0.0.0, reachable from the network" in text, text + stderr
    assert "TLS reverse proxy" in text and "[web] behind_tls" in text
