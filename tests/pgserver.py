"""A private PostgreSQL server for the clinic tests and bench/clinic_replication.py.

Debian's ``postgresql`` package keeps ``initdb`` and ``pg_ctl`` in the version's own bin folder
(not on PATH) and they refuse to run as root: as root they run through ``runuser`` as the
``postgres`` user (``nobody`` where that is missing), on a data folder of their own under /tmp.
The server listens on a Unix socket in that folder only (no TCP), with password (SCRAM)
authentication. Benches import this too, so it needs nothing beyond the standard library.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

PASSWORD = "clinic-test-password"
USER = "gazetable"
DBNAME = "clinic"


def pg_bin() -> Path | None:
    """The newest installed server version's bin folder (``/usr/lib/postgresql/<v>/bin``)."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    if found:
        return Path(found[-1]).parent
    on_path = shutil.which("initdb")
    return Path(on_path).parent if on_path else None


def unavailable() -> str | None:
    """Why no server can be started here (None: it can)."""
    if pg_bin() is None:
        return "PostgreSQL server binaries not installed (Debian package postgresql; deploy/apt-packages.txt)"
    if os.geteuid() == 0 and shutil.which("runuser") is None:
        return "running as root without runuser (initdb refuses root)"
    return None


class PgServer:
    """``initdb`` + ``pg_ctl start`` in a fresh folder; :meth:`stop` / :meth:`start` for outages."""

    def __init__(self) -> None:
        why = unavailable()
        if why:
            raise RuntimeError(why)
        self.bin = pg_bin()
        self.folder = Path(tempfile.mkdtemp(prefix="gazetable-pg-"))
        self.data = self.folder / "data"
        self.password_file = self.folder / "password"
        self.password_file.write_text(PASSWORD + "\n", encoding="utf-8")
        self._user = None
        if os.geteuid() == 0:
            self._user = "postgres" if _has_user("postgres") else "nobody"
            shutil.chown(self.folder, user=self._user)
            os.chmod(self.folder, 0o755)
        pwfile = self.folder / "pw.init"
        pwfile.write_text(PASSWORD + "\n", encoding="utf-8")
        os.chmod(pwfile, 0o644)
        self._run("initdb", "-D", str(self.data), "-U", USER, "--auth=scram-sha-256", f"--pwfile={pwfile}",
                  "-E", "UTF8", "--no-sync", "--no-instructions")
        pwfile.unlink()
        self.start()
        import psycopg  # the test's own venv

        with psycopg.connect(self.dsn("postgres"), password=PASSWORD, autocommit=True) as c:
            c.execute(f"CREATE DATABASE {DBNAME}")

    def _run(self, tool: str, *args: str) -> str:
        cmd = [str(self.bin / tool), *args]
        if self._user:
            cmd = ["runuser", "-u", self._user, "--", *cmd]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"{tool} failed ({out.returncode}): {out.stderr or out.stdout}")
        return out.stdout

    def dsn(self, dbname: str = DBNAME) -> str:
        """A libpq URI (no password) to ``dbname`` over the server's Unix socket."""
        return f"postgresql://{USER}@/{dbname}?host={self.folder}"

    def start(self) -> None:
        self._run("pg_ctl", "-D", str(self.data), "-w", "-t", "60", "-l", str(self.folder / "log"), "-o",
                  f"-c listen_addresses='' -k {self.folder} -c fsync=off -c synchronous_commit=off "
                  "-c full_page_writes=off", "start")

    def stop(self, *, mode: str = "fast") -> None:
        self._run("pg_ctl", "-D", str(self.data), "-w", "-t", "60", "-m", mode, "stop")

    def tool(self, name: str) -> Path:
        """A client tool of the same version (pg_dump, pg_restore)."""
        return self.bin / name

    def close(self) -> None:
        try:
            self.stop(mode="immediate")
        except RuntimeError:
            pass  # already stopped
        shutil.rmtree(self.folder, ignore_errors=True)


def _has_user(name: str) -> bool:
    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False
