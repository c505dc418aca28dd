"""Pydantic request and response models of the REST API (``extra="forbid"``: typos are 422s)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Callable, Literal

from pydantic import BaseModel, ConfigDict, Field

from gazetable.core.types import Marker, MarkerKind
from gazetable.web.users import Role

logger = logging.getLogger(__name__)

CHILD_CODE_PATTERN = r"^[A-Za-z0-9_-]{2,32}$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LoginRequest(_Strict):
    username: str = Field(min_length=1, max_length=64, description="Therapist account name.")
    password: str = Field(min_length=1, max_length=1024, description="The account's password.")


class LoginResponse(_Strict):
    user: str
    csrf_token: str = Field(description="Send this in the X-CSRF-Token header of every POST/PUT/PATCH/DELETE.")
    must_change_password: bool = Field(default=False, description="The account still has its one-time password.")


class PasswordChange(_Strict):
    current: str = Field(min_length=1, max_length=1024)
    new: str = Field(min_length=12, max_length=1024, description="At least 12 characters, not the user name.")


class HealthResponse(_Strict):
    status: Literal["ok", "degraded"]
    sensors: dict[str, str] = Field(default_factory=dict, description="Sensor id -> state.")
    stages: dict[str, int] = Field(default_factory=dict,
                                   description="Stage name -> errors so far, for the stages that raised.")


class ChildCreate(_Strict):
    code: str = Field(pattern=CHILD_CODE_PATTERN,
                      description="Pseudonymous code (2-32 letters, digits, '_' or '-'); never a name.")
    note: str = Field(default="", max_length=500, description="Free text; no identifying data.")


class ChildOut(_Strict):
    code: str
    created: str | None = None
    sessions: int = 0


class EraseRequest(_Strict):
    confirm: str = Field(description="Must repeat the child's code: erasure removes every row and file.")


class EraseResponse(_Strict):
    code: str
    erased: dict[str, int] = Field(description="Rows (or files) removed, by table.")


class SessionStart(_Strict):
    child_code: str = Field(pattern=CHILD_CODE_PATTERN, description="The child this session is about.")
    allow_video: bool = Field(default=False, description="Whether the dashboard may show a camera thumbnail.")
    note: str = Field(default="", max_length=500)


class SessionOut(_Strict):
    session_id: int
    child_code: str | None = None
    state: str = ""
    started: str | None = None
    ended: str | None = None
    allow_video: bool = False
    extra: dict[str, Any] = Field(default_factory=dict)


class SessionDetail(SessionOut):
    counts: dict[str, int] = Field(default_factory=dict, description="Rows stored per kind.")
    episodes: list[dict[str, Any]] = Field(default_factory=list)
    markers: list[dict[str, Any]] = Field(default_factory=list)


class MarkerIn(_Strict):
    kind: MarkerKind
    note: str = Field(default="", max_length=500)
    target_id: str | None = Field(default=None, max_length=64)
    t_ns: int | None = Field(default=None, ge=0, description="Host-monotonic time; now when omitted.")


class MarkerOut(_Strict):
    session_id: int
    marker: dict[str, Any]


class ObjectLabel(_Strict):
    label: str = Field(min_length=1, max_length=64, pattern=r"^[^\x00-\x1f<>]+$",
                       description="What the therapist calls this object (e.g. 'red car').")


class ObjectOut(_Strict):
    object_id: str
    label: str
    centroid_mm: tuple[float, float, float] | None = None
    extent_mm: tuple[float, float, float] | None = None
    kind: str = "object"


class CorrectionIn(_Strict):
    kind: Literal["wrong", "was"] = Field(description="'wrong': the decision was wrong; 'was': the child "
                                          "looked at ``target``.")
    target: str | None = Field(default=None, max_length=64, description="With 'was': the target id.")
    t_s: float | None = Field(default=None, ge=0, le=86400,
                              description="Seconds into the session (from its first stored row); now when omitted "
                              "(a running session only).")
    note: str = Field(default="", max_length=500)


class NoteIn(_Strict):
    text: str = Field(min_length=1, max_length=2000, description="Free text about the session; no names.")


class CalibrationStatus(_Strict):
    rig_name: str
    rig_date: str
    sensors: dict[str, dict[str, Any]] = Field(description="Per sensor: role, resolution, rms_px, date.")
    latest: dict[str, Any] | None = Field(default=None, description="The last stored calibration, if any.")


class StateOut(_Strict):
    session_id: int | None = None
    child_code: str | None = None
    tracking_sensor: str | None = None
    tracking_reason: str = ""
    map_target: str | None = None
    health: dict[str, dict[str, Any]] = Field(default_factory=dict)
    objects: list[dict[str, Any]] = Field(default_factory=list)
    stage_faults: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="Stages that raised: errors so far, the last error, whether within 10 s.")


class UserOut(_Strict):
    name: str
    role: Role
    one_time: bool = Field(description="Still on a one-time password (first login or an admin's reset).")
    created_s: float = Field(description="Unix time the account was made.")


class UserCreate(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{2,64}$", description="Account name.")
    role: Role = "therapist"
    password: str | None = Field(default=None, min_length=12, max_length=1024,
                                 description="At least 12 characters, not the name; omitted: a one-time password "
                                 "is made and returned once.")


class RoleChange(_Strict):
    role: Role


class OneTimePassword(_Strict):
    name: str
    one_time_password: str | None = Field(description="Shown once; the account must change it after logging in.")
    logins_ended: int = 0


class AuditRow(_Strict):
    id: int
    at: str = Field(description="Local time with UTC offset.")
    who: str = Field(description="Account name, or local:<os user> for a command on the table PC.")
    action: str = Field(description="viewed_session, viewed_report, exported, exported_all, erased, calibrated, "
                        "account_changed.")
    child_code: str | None = None
    session_id: int | None = None
    detail: str = ""


@dataclass(slots=True)
class Controls:
    """Hooks into the running pipeline, shared by the API and the dashboard's panels.

    Each is optional: without it the change is still stored, the pipeline just is not told.
    """

    on_session_start: Callable[[int, str, bool], None] | None = None
    on_session_stop: Callable[[int], None] | None = None
    on_marker: Callable[[Marker], None] | None = None
    on_object_label: Callable[[str, str], None] | None = None
    doctor_report: Callable[[], dict[str, Any]] | None = None  # GET /doctor: the running service's checks
    # a stored correction (its row) and, when it names a table object, its Confirmation
    # (web/corrections.py) for the child's learned prior
    on_correction: Callable[[dict[str, Any], Any], None] | None = None
