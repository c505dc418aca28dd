"""Decoding the published JSON payloads against the shipped JSON Schemas (no gazetable imports)."""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path
from typing import Any

import jsonschema

logger = logging.getLogger(__name__)


def schema_dir() -> Path:
    """Where gazetable ships its per-key JSON Schemas (located without importing gazetable)."""
    spec = importlib.util.find_spec("gazetable")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("gazetable is not installed: no JSON Schemas to validate against")
    # The schemas are package data of gazetable.service; find them by path, not by import.
    for base in spec.submodule_search_locations:
        for cand in (Path(base) / "service" / "schemas", Path(base).parent / "service" / "schemas"):
            if cand.is_dir():
                return cand
    sub = importlib.util.find_spec("gazetable.service")
    if sub is not None and sub.submodule_search_locations:
        return Path(list(sub.submodule_search_locations)[0]) / "schemas"
    raise FileNotFoundError("gazetable's JSON Schemas not found")


class Decoder:
    """Validates payloads by their ``schema`` field; counts and logs (once per kind) bad ones."""

    def __init__(self, *, directory: Path | None = None) -> None:
        self._validators: dict[str, jsonschema.protocols.Validator] = {}
        d = directory or schema_dir()
        for f in sorted(d.glob("*.json")):
            doc = json.loads(f.read_text(encoding="utf-8"))
            sid = doc.get("$id") or doc.get("properties", {}).get("schema", {}).get("const")
            if sid:
                self._validators[str(sid)] = jsonschema.Draft202012Validator(doc)
        if not self._validators:
            raise FileNotFoundError(f"no JSON Schemas in {d}")
        self.malformed: dict[str, int] = {}

    def known(self) -> list[str]:
        return sorted(self._validators)

    def decode(self, payload: bytes, *, key: str = "") -> dict[str, Any] | None:
        """The message as a dict, or None (counted) when it is not valid for its schema."""
        try:
            msg = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            return self._bad("not JSON", key)
        if not isinstance(msg, dict):
            return self._bad("not an object", key)
        v = self._validators.get(str(msg.get("schema")))
        if v is None:
            return self._bad(f"unknown schema {msg.get('schema')!r}", key)
        err = next(iter(v.iter_errors(msg)), None)
        if err is not None:
            return self._bad(f"{msg.get('schema')}: {err.message}", key)
        return msg

    def _bad(self, why: str, key: str) -> None:
        kind = why.split(":")[0]
        n = self.malformed.get(kind, 0)
        self.malformed[kind] = n + 1
        if n == 0:
            logger.warning("ignoring malformed message on %s (%s); further ones of this kind are counted", key, why)
        return None

    @property
    def malformed_total(self) -> int:
        return sum(self.malformed.values())
