"""``GET /doctor``: the table's checks (the rows of ``gazetable doctor``) on the running service.

Admins only (it names devices, serials, paths and groups). The rows come from
``app.state.controls.doctor_report`` (the composition root's hook into the running daemon);
without one the answer is 404.
"""

from __future__ import annotations

import logging
from typing import Literal

from fastapi import HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field

from gazetable.web.admin import admin_router

logger = logging.getLogger(__name__)

router = admin_router()


class DoctorRow(BaseModel):
    model_config = ConfigDict(extra="forbid")
    check: str = Field(description="What was checked: frames, size, rate, face, depth, event box, model, rig, ...")
    subject: str = Field(description="On what: a sensor id, an endpoint, a file.")
    status: Literal["pass", "warn", "fail"] = Field(description="Only fail rows mean the table is not ready.")
    detail: str = Field(description="What was found.")
    todo: str = Field(default="", description="What to do about a failing row.")


class DoctorOut(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    schema_: str = Field(alias="schema", description="gazetable.doctor/1")
    ok: bool = Field(description="No row failed.")
    failed: int = Field(description="How many rows failed.")
    rows: list[DoctorRow]


@router.get("/doctor", response_model=DoctorOut, response_model_by_alias=True,
            responses={404: {"description": "no doctor in this process (the API runs without the service)"}})
def doctor(request: Request) -> DoctorOut:
    """Every check of ``gazetable doctor`` on the running service: its sensors as they deliver now, the
    event box's heartbeat, Zenoh, model, data directory, groups, clock and rig."""
    hook = request.app.state.controls.doctor_report
    if hook is None:
        raise HTTPException(status_code=404, detail="no doctor in this process")
    return DoctorOut.model_validate(hook())
