"""The doctor's rows: what was checked, on what, the verdict, what was found and what to do.

``warn`` rows say something worth knowing that does not keep the table from running (the
twin's unsynchronised clock, no event box fitted); only ``fail`` rows make the exit code 1.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from typing import Any, Literal

logger = logging.getLogger(__name__)

Status = Literal["pass", "warn", "fail"]


@dataclass(frozen=True, slots=True)
class Row:
    check: str
    subject: str
    status: Status
    detail: str
    todo: str = ""


def passed(check: str, subject: str, detail: str) -> Row:
    return Row(check, subject, "pass", detail)


def failed(check: str, subject: str, detail: str, todo: str) -> Row:
    return Row(check, subject, "fail", detail, todo)


def warned(check: str, subject: str, detail: str, todo: str = "") -> Row:
    return Row(check, subject, "warn", detail, todo)


@dataclass(frozen=True, slots=True)
class Report:
    rows: tuple[Row, ...]

    @property
    def ok(self) -> bool:
        return all(r.status != "fail" for r in self.rows)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": "gazetable.doctor/1", "ok": self.ok,
                "failed": sum(r.status == "fail" for r in self.rows), "rows": [asdict(r) for r in self.rows]}
