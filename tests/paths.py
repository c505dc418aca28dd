"""Where the tests find the shared real data (the DREAM sample), wherever the checkout lives.

CI clones the repo with a copy of ``shared/`` beside it (``../shared``); a developer's checkout
may sit elsewhere, so ``$GAZETABLE_SHARED`` and the workplace's ``/work/shared`` are tried too.
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _dream_dir() -> Path:
    candidates = [Path(os.environ["GAZETABLE_SHARED"]) if os.environ.get("GAZETABLE_SHARED") else None,
                  ROOT.parent / "shared", Path("/work/shared")]
    for c in candidates:
        if c is not None and (c / "datasets" / "dream" / "data_example.json").is_file():
            return c / "datasets" / "dream"
    return ROOT.parent / "shared" / "datasets" / "dream"


DREAM_DIR = _dream_dir()
