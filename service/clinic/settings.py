"""The ``[clinic]`` section: where the clinic store is and how this table reaches it.

The password never sits in the TOML: it comes from ``password_file`` (one line, mode 0600), the
environment variable named by ``password_env``, or libpq's own ``~/.pgpass``. Connections to
another machine should use ``sslmode=verify-full`` (with ``sslrootcert``) in the DSN.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

DEFAULT_PASSWORD_ENV = "GAZETABLE_CLINIC_PASSWORD"


class ClinicConfig(BaseModel):
    """How this table replicates to the clinic's PostgreSQL store."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dsn: str = Field(min_length=1, description="libpq connection string or URI of the clinic store, without "
                     "the password, e.g. postgresql://gazetable@clinic-db/gazetable?sslmode=verify-full.")
    password_file: Path | None = Field(default=None, description="File holding the database password (0600).")
    password_env: str = Field(default=DEFAULT_PASSWORD_ENV, pattern=r"^[A-Z_][A-Z0-9_]{0,63}$",
                              description="Environment variable holding the password (when no password_file).")
    poll_s: float = Field(default=0.5, gt=0, le=10, description="How often new rows are looked for and sent (s).")
    batch_rows: int = Field(default=2000, ge=10, le=100_000,
                            description="Rows per table per batch (one transaction on the clinic store).")
    connect_timeout_s: float = Field(default=3.0, gt=0, le=60,
                                     description="How long one connection attempt to the clinic store may take (s).")
    dashboards: dict[str, str] = Field(default_factory=dict, description="The supervisor screen's links: table "
                                       "id -> that table's dashboard URL.")

    @field_validator("dsn")
    @classmethod
    def _no_password(cls, dsn: str) -> str:
        from psycopg.conninfo import conninfo_to_dict  # the config loads fast when no clinic is set

        try:
            parts = conninfo_to_dict(dsn)
        except Exception as exc:  # psycopg.ProgrammingError: the libpq parser's message
            raise ValueError(f"not a PostgreSQL connection string ({exc})") from None
        if parts.get("password"):
            raise ValueError("the DSN holds a password; put it in password_file or the environment variable "
                             f"{DEFAULT_PASSWORD_ENV}, never in the TOML")
        return dsn

    def password(self) -> str | None:
        """The password from ``password_file`` or ``password_env`` (None: libpq's defaults, e.g. ~/.pgpass).

        Raises:
            OSError: the password file cannot be read (its path and the reason).
        """
        if self.password_file is not None:
            try:
                return self.password_file.read_text(encoding="utf-8").strip()
            except OSError as exc:
                raise OSError(f"clinic.password_file {self.password_file}: {exc.strerror or exc}") from None
        return os.environ.get(self.password_env) or None
