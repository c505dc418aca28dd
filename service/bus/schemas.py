"""Generate (and check) the JSON Schemas shipped in ``gazetable/service/schemas/``.

Run ``python -m gazetable.service.bus.schemas`` after changing a message type; the test
``test_bus_schemas`` fails while the shipped files differ from what this generates.
"""

from __future__ import annotations

import argparse
import json
import logging
from importlib import resources
from pathlib import Path
from typing import Any

from gazetable.service.bus.payloads import MESSAGE_SCHEMAS, envelope_schemas

logger = logging.getLogger(__name__)


def generate() -> dict[str, dict[str, Any]]:
    """Every schema by file stem (``gaze`` -> ``gaze.schema.json``)."""
    out = {stem: msg.json_schema() for stem, msg in MESSAGE_SCHEMAS.items()}
    out.update(envelope_schemas())
    return out


def render(schema: dict[str, Any]) -> str:
    """The exact text of a shipped schema file."""
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def schema_dir() -> Path:
    """Where the shipped schemas live (inside the installed package)."""
    return Path(str(resources.files("gazetable.service") / "schemas"))


def load_schema(stem: str) -> dict[str, Any]:
    """A shipped schema by stem; ``KeyError`` naming the stem and the folder if absent."""
    path = schema_dir() / f"{stem}.schema.json"
    if not path.is_file():
        raise KeyError(f"no shipped schema {path.name} in {path.parent}")
    return json.loads(path.read_text(encoding="utf-8"))


def write_all(folder: Path) -> list[Path]:
    """Write every schema into ``folder``; returns the files written."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for stem, schema in sorted(generate().items()):
        path = folder / f"{stem}.schema.json"
        path.write_text(render(schema), encoding="utf-8")
        written.append(path)
    return written


def stale_files(folder: Path) -> list[str]:
    """Names of shipped files that differ from (or are missing versus) the generated ones."""
    bad = []
    for stem, schema in generate().items():
        path = folder / f"{stem}.schema.json"
        if not path.is_file() or path.read_text(encoding="utf-8") != render(schema):
            bad.append(path.name)
    return sorted(bad)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=schema_dir(), help="target folder")
    parser.add_argument("--check", action="store_true", help="only report stale files")
    args = parser.parse_args(argv)
    if args.check:
        bad = stale_files(args.out)
        for name in bad:
            print(f"stale: {args.out / name}")
        return 1 if bad else 0
    for path in write_all(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
