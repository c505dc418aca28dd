"""``gazetable``: the console script. Each command group lives in its own module."""

from __future__ import annotations

import importlib
import logging
import sys

import typer

import gazetable.cli  # noqa: F401  (sets the depthai environment first)
from gazetable.service import exit_guard

app = typer.Typer(help="gazetable: where a child looks at a therapy intervention table.",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)

# (module, kind, name): "group" adds module.app as `gazetable NAME ...`; "commands" calls
# module.register(app) which adds top-level commands.
COMMAND_MODULES: list[tuple[str, str, str]] = [
    ("gazetable.cli.models_cmd", "group", "models"),
    ("gazetable.cli.twin_cmd", "group", "twin"),
    ("gazetable.cli.run_cmd", "commands", "run/demo"),
    ("gazetable.cli.record_cmd", "commands", "record/replay"),
    ("gazetable.cli.config_cmd", "group", "config"),
    ("gazetable.robot.app", "commands", "robot"),
    ("gazetable.cli.bus_cmd", "commands", "listen"),
    ("gazetable.cli.dream_cmd", "commands", "import-dream/export"),
    ("gazetable.cli.web_cmd", "commands", "user/child/report"),
    ("gazetable.cli.calibrate_cmd", "group", "calibrate"),
    ("gazetable.cli.devices_cmd", "group", "devices"),
    ("gazetable.cli.doctor_cmd", "commands", "doctor"),
]


def _register() -> None:
    for mod_name, kind, name in COMMAND_MODULES:
        mod = importlib.import_module(mod_name)
        if kind == "group":
            app.add_typer(mod.app, name=name)
        else:
            mod.register(app)


_register()


def setup_logging(level: str = "INFO") -> None:
    """Journald-friendly lines on stderr: no timestamps (journald adds them), level and logger."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s", force=True)


def main() -> None:
    """The console entry point (the process itself): service commands get an exit guard.

    No stack dump on a signal (``faulthandler.register``): it reads the other threads' frames
    while they run: in 4 of 13 tries here the service died mid-dump, and once it then ignored SIGTERM.
    """
    setup_logging()
    exit_guard.enable_for_process()
    app()


if __name__ == "__main__":
    main()
