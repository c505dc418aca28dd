"""The import-linter contracts of DESIGN.md (layers; only the composition root imports the twin).

The editable install maps folders with a meta-path finder that grimp cannot walk, so the test
lays the package out as it is installed (``gazetable/core``, ...) in a temporary folder.
"""

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _installed_layout(dst: Path) -> None:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for pkg, folder in sorted(cfg.items(), key=lambda kv: kv[0].count(".")):
        if (ROOT / folder / "__init__.py").exists():
            shutil.copytree(ROOT / folder, dst / pkg.replace(".", "/"), ignore=ignore, dirs_exist_ok=True)


def test_import_contracts_hold(tmp_path):
    _installed_layout(tmp_path)
    lint = Path(sys.executable).with_name("lint-imports")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    proc = subprocess.run([str(lint), str(ROOT / "pyproject.toml")], cwd=tmp_path, env=env,
                          capture_output=True, text=True)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "0 broken" in out and "broken" in out


def _lint_with(tmp_path: Path, module: str, text: str) -> subprocess.CompletedProcess[str]:
    """import-linter on the installed layout with one extra module (``gazetable/<module>.py``)."""
    _installed_layout(tmp_path)
    (tmp_path / "gazetable" / f"{module}.py").write_text(text)
    lint = Path(sys.executable).with_name("lint-imports")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    return subprocess.run([str(lint), str(ROOT / "pyproject.toml")], cwd=tmp_path, env=env,
                          capture_output=True, text=True)


def test_contracts_catch_a_violation(tmp_path):
    """The check can fail: a core module importing the service layer is reported."""
    proc = _lint_with(tmp_path, "core/bad_import", "import gazetable.service\n")
    assert proc.returncode != 0
    assert "gazetable.core.bad_import" in proc.stdout + proc.stderr


def test_only_the_pipeline_spec_builds_the_stage_threads(tmp_path):
    """A module other than service/pipeline_spec.py importing the stage loops is reported."""
    proc = _lint_with(tmp_path, "service/own_loops", "from gazetable.service import frame_loops\n")
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "Only the pipeline spec builds the stage threads BROKEN" in out, out
    assert "gazetable.service.own_loops" in out
