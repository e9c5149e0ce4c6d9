"""A throwaway PostgreSQL cluster for the fleet tests and benchmarks: initdb + pg_ctl.

    cluster = PgCluster(Path(tempfile.mkdtemp()))
    cluster.start()                       # initdb on first use, then pg_ctl start
    url = cluster.create_database("t1")   # postgresql://fleet@127.0.0.1:PORT/t1
    cluster.stop()

The server listens on loopback only, on a free port, with no Unix socket, and trusts
local connections (user `fleet`, a superuser of this cluster only). Binaries come from
$SRT_PG_BINDIR, `pg_config --bindir`, or the newest /usr/lib/postgresql/*/bin (Debian's
`postgresql` package: `make test` installs it when missing).

initdb and postgres refuse to run as root. As root (CI on a fresh Debian), the cluster's
programs run as the unprivileged `postgres` user that Debian's package creates (else
`nobody`): the data directory is handed to that user and each program is started with
that uid; nothing else changes.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import socket
import subprocess
import time
from pathlib import Path

USER = "fleet"  # the cluster's superuser (not an OS account)
BINDIR_ENV = "SRT_PG_BINDIR"

# Test clusters trade durability for speed: a crash of the machine loses the cluster,
# which is thrown away anyway. A benchmark cluster keeps the defaults (durable commits).
FAST_SETTINGS = {"fsync": "off", "synchronous_commit": "off", "full_page_writes": "off"}


class PgUnavailable(RuntimeError):
    """PostgreSQL's server programs are not installed; the message says how to get them."""


def find_bindir() -> Path:
    """The folder holding initdb, pg_ctl and postgres."""
    env = os.environ.get(BINDIR_ENV)
    candidates: list[Path] = [Path(env)] if env else []
    pg_config = shutil.which("pg_config")
    if pg_config:
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            out = subprocess.run([pg_config, "--bindir"], capture_output=True, text=True,
                                 timeout=10, check=True).stdout.strip()
            candidates.append(Path(out))

    def version(p: str) -> float:
        try:
            return float(Path(p).parent.name)
        except ValueError:
            return 0.0

    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"),
                                           key=version, reverse=True)]
    on_path = shutil.which("initdb")
    if on_path:
        candidates.append(Path(on_path).resolve().parent)
    for c in candidates:
        if (c / "initdb").is_file() and (c / "pg_ctl").is_file():
            return c
    raise PgUnavailable(
        "PostgreSQL server programs (initdb, pg_ctl) not found: install Debian's "
        "`postgresql` (`make test` does it as root; otherwise `sudo apt-get install "
        f"postgresql`), or set {BINDIR_ENV} to the folder holding initdb"
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _server_account() -> pwd.struct_passwd | None:
    """The unprivileged account to run the server as when we are root, else None."""
    if os.geteuid() != 0:
        return None
    for name in ("postgres", "nobody"):
        with contextlib.suppress(KeyError):
            return pwd.getpwnam(name)
    raise PgUnavailable("running as root and there is no `postgres` or `nobody` account "
                        "to run the PostgreSQL server as (initdb refuses root)")


class PgCluster:
    """One cluster in `root` (data in root/data, log in root/server.log)."""

    def __init__(self, root: Path, *, settings: dict[str, str] | None = None) -> None:
        self.root = Path(root)
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.settings = dict(FAST_SETTINGS if settings is None else settings)
        self.bindir = find_bindir()
        self.account = _server_account()
        self.port: int | None = None

    # -- running the cluster's programs -------------------------------------------------

    def _run(self, program: str, *args: str, timeout: float = 120) -> None:
        kw: dict = {}
        if self.account is not None:
            kw = {"user": self.account.pw_uid, "group": self.account.pw_gid,
                  "extra_groups": [], "cwd": str(self.root)}
        env = {**os.environ, "LC_ALL": "C", "LANG": "C"}
        p = subprocess.run([str(self.bindir / program), *args], capture_output=True,
                           text=True, timeout=timeout, env=env, check=False, **kw)
        if p.returncode != 0:
            log = self.log.read_text(errors="replace")[-2000:] if self.log.exists() else ""
            raise RuntimeError(f"{program} {' '.join(args)} failed ({p.returncode}): "
                               f"{p.stderr.strip() or p.stdout.strip()}\n{log}")

    def _own(self, path: Path) -> None:
        if self.account is not None:
            os.chown(path, self.account.pw_uid, self.account.pw_gid)

    @property
    def initialised(self) -> bool:
        return (self.data / "PG_VERSION").is_file()

    def _check_reachable(self) -> None:
        """As root, the server's account must be able to walk down to the cluster."""
        if self.account is None:
            return
        for d in self.root.resolve().parents:
            st = d.stat()
            if not (st.st_mode & 0o001 or (st.st_uid == self.account.pw_uid
                                           and st.st_mode & 0o100)):
                raise RuntimeError(
                    f"the PostgreSQL server runs as {self.account.pw_name!r} and cannot enter "
                    f"{d} (mode {oct(st.st_mode & 0o777)}): put the cluster under a folder "
                    "others may traverse, such as one made by tempfile.mkdtemp() in /tmp")

    def init(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        self._check_reachable()
        self._own(self.root)
        self._run("initdb", "-D", str(self.data), "-U", USER, "--auth=trust", "-E", "UTF8",
                  "--no-locale", "--no-instructions")

    def _write_settings(self, port: int) -> None:
        conf = {
            "port": str(port),
            "listen_addresses": "'127.0.0.1'",
            "unix_socket_directories": "''",
            "max_connections": "100",
            **self.settings,
        }
        # postgresql.auto.conf is read last and overrides postgresql.conf: one place that
        # this helper owns and rewrites on every start (the port changes).
        lines = [f"{k} = {v}" for k, v in conf.items()]
        auto = self.data / "postgresql.auto.conf"
        auto.write_text("# written by tests/pgcluster.py\n" + "\n".join(lines) + "\n")
        self._own(auto)

    def start(self) -> None:
        if not self.initialised:
            self.init()
        last: Exception | None = None
        for _ in range(3):  # the free port may be taken between choosing and binding it
            port = free_port()
            self._write_settings(port)
            try:
                if not self.log.exists():
                    self.log.touch()
                self._own(self.log)
                self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w",
                          "-t", "60", "start")
            except RuntimeError as e:
                last = e
                continue
            self.port = port
            return
        raise RuntimeError(f"the PostgreSQL test cluster did not start: {last}")

    def stop(self) -> None:
        if self.port is None:
            return
        with contextlib.suppress(RuntimeError, subprocess.TimeoutExpired):
            self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "-t", "60", "stop")
        self.port = None

    # -- databases ------------------------------------------------------------------------

    def url(self, dbname: str = "postgres") -> str:
        if self.port is None:
            raise RuntimeError("the cluster is not running")
        return f"postgresql://{USER}@127.0.0.1:{self.port}/{dbname}"

    def create_database(self, name: str, template: str | None = None) -> str:
        """CREATE DATABASE name (from `template`, e.g. an already migrated one); its URL."""
        import psycopg

        with psycopg.connect(self.url(), autocommit=True) as conn:
            sql = f'CREATE DATABASE "{name}"'
            if template:
                sql += f' TEMPLATE "{template}"'
            for attempt in range(20):
                try:
                    conn.execute(sql)
                    break
                except psycopg.errors.ObjectInUse:
                    # A template must have no other session: a pool closing its last
                    # connection may still be logging out.
                    if attempt == 19:
                        raise
                    time.sleep(0.1)
        return self.url(name)

    def drop_database(self, name: str) -> None:
        import psycopg

        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
