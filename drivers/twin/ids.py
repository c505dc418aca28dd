"""Integer ids of the twin's per-pixel id buffers (uint16; 0 = nothing/background)."""

from __future__ import annotations

NONE = 0
TABLE = 1
ROOM = 2
SKIN = 3
HAIR = 4
CLOTHES = 5
EYE_BASE = {"left": 10, "right": 13}  # + 0 sclera, + 1 iris, + 2 pupil (the child's left/right)
SCLERA = {e: b for e, b in EYE_BASE.items()}
IRIS = {e: b + 1 for e, b in EYE_BASE.items()}
PUPIL = {e: b + 2 for e, b in EYE_BASE.items()}
ROBOT = 20
THERAPIST = 21
OCCLUDER = 22
EVENT_BOX = 23
LED = 24
BOARD = 25
OBJECT_BASE = 100  # object k of the scenario (in file order) is 100 + k

LEGEND: dict[int, str] = {
    NONE: "none", TABLE: "table", ROOM: "room", SKIN: "skin", HAIR: "hair", CLOTHES: "clothes",
    10: "left_sclera", 11: "left_iris", 12: "left_pupil", 13: "right_sclera", 14: "right_iris",
    15: "right_pupil", ROBOT: "robot", THERAPIST: "therapist", OCCLUDER: "occluder",
    EVENT_BOX: "event_box", LED: "led", BOARD: "board",
}
FACE_IDS = (SKIN, 10, 11, 12, 13, 14, 15)
