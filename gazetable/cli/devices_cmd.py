"""``gazetable devices`` (what is plugged in), ``devices config`` and ``devices udev`` (files from it).

The listing comes from this machine (``udevadm``, ``v4l2-ctl``, depthai over USB, pyserial) or
from ``--listing FILE``, a listing another run printed with ``--json``. Both writers ask on a
terminal which webcam is the child's left, centre and right camera and which OAK is which,
unless ``--assign`` says it, and write their file whole (a temporary file renamed) or not at
all.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Callable, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from gazetable.cli.devices_assign import AssignError, Assignment, assign, config_toml, parse_assign, rules_for
from gazetable.core.rig import Rig, RigError, default_rig, load_rig
from gazetable.drivers.discovery.listing import Listing, discover

logger = logging.getLogger(__name__)
console = Console()
err = Console(stderr=True, soft_wrap=True)
app = typer.Typer(help="The devices plugged in, and a config and udev rules for them.", invoke_without_command=True)

ListingOpt = typer.Option(None, "--listing", help="A listing printed by `gazetable devices --json` (default: this machine).")
AssignOpt = typer.Option("", "--assign", help="SENSOR=DEVICE,...: webcams by serial, USB port or path; OAKs by MXID; "
                                              "eventbox by port (default: asked on a terminal).")
RigOpt = typer.Option(None, "--rig", help="The rig whose sensors get devices (default: the embedded rig).")


def _listing(path: Optional[Path]) -> Listing:
    if path is None:
        return discover()
    try:
        return Listing.from_dict(json.loads(path.read_text(encoding="utf-8")), source=str(path))
    except (OSError, json.JSONDecodeError, ValueError) as exc:
        err.print(f"[red]gazetable devices: {escape(str(exc))}[/]")
        raise typer.Exit(2) from None


def _formats(cam) -> str:  # noqa: ANN001 - a Webcam
    parts = []
    for f in cam.formats:
        sizes = []
        for s in f.sizes:
            size = f"{s.width}x{s.height}" if (s.width, s.height) == (s.max_width, s.max_height) else \
                f"{s.width}x{s.height}-{s.max_width}x{s.max_height}"
            sizes.append(f"{size}@{s.best_fps():g}")
        parts.append(f"{f.fourcc} " + ", ".join(sizes[:4]) + (", ..." if len(sizes) > 4 else ""))
    return "; ".join(parts) or "-"


def print_listing(listing: Listing) -> None:
    t = Table(title="webcams")
    for c in ("node", "camera", "serial / USB port", "stable path", "formats (size@best fps)", "notes"):
        t.add_column(c)
    for w in listing.webcams:
        t.add_row(w.node, escape(w.name), escape(w.key or "-"), escape(w.stable_path), escape(_formats(w)),
                  escape("; ".join(w.notes)))
    console.print(t)
    t = Table(title="OAK depth units")
    for c in ("mxid", "product", "USB port", "USB speed", "calibration", "notes"):
        t.add_column(c)
    for o in listing.oaks:
        t.add_row(o.mxid, escape(o.product or "-"), o.port or "-", o.usb_speed or "-",
                  {True: ", ".join(o.cameras), False: "none", None: "?"}[o.calibrated], escape("; ".join(o.notes)))
    console.print(t)
    t = Table(title="serial ports (USB)")
    for c in ("port", "serial", "USB id", "description", "location"):
        t.add_column(c)
    for p in listing.serial_ports:
        t.add_row(p.device, p.serial or "-", f"{p.vendor_id}:{p.product_id}", escape(p.description), p.location or "-")
    console.print(t)
    for p in listing.problems:
        console.print(f"[yellow]{escape(p)}[/]")


@app.callback()
def devices(ctx: typer.Context, as_json: bool = typer.Option(False, "--json", help="Print the listing as JSON."),
            no_probe: bool = typer.Option(False, "--no-probe", help="Do not open the OAKs (speed and calibration unknown).")) -> None:
    """List the webcams (formats, serials), OAKs (MXID, USB speed, calibration) and serial ports."""
    if ctx.invoked_subcommand is not None:
        return
    listing = discover(probe_oaks=not no_probe)
    if as_json:
        print(json.dumps(listing.to_dict(), indent=1))
    else:
        print_listing(listing)


def _ask(question: str, choices: list[str]) -> int | None:
    console.print(f"[bold]{escape(question)}[/]")
    for i, c in enumerate(choices, start=1):
        console.print(f"  {i}) {escape(c)}")
    while True:
        answer = typer.prompt("number (0: none)", default="0")
        if answer.isdigit() and 0 <= int(answer) <= len(choices):
            return int(answer) - 1 if int(answer) else None
        console.print(f"[red]a number from 0 to {len(choices)}[/]")


def _produce(out: Path, listing: Optional[Path], rig_path: Optional[Path], given: str, what: str,
             build: Callable[[Assignment, Rig], str]) -> Assignment:
    """Assign the listing's devices to the rig's sensors, build the file's text, write it whole."""
    try:
        rig = load_rig(rig_path) if rig_path else default_rig()
        a = assign(_listing(listing), rig, given=parse_assign(given), ask=_ask if sys.stdin.isatty() else None)
        text = build(a, rig)
    except (AssignError, RigError, ValueError) as exc:
        err.print(f"[red]gazetable devices {what}: {escape(str(exc))}[/]")
        raise typer.Exit(2) from None
    _write(out, text)
    for n in a.notes:
        err.print(f"[yellow]{escape(n)}[/]")
    return a


def _write(out: Path, text: str) -> None:
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        err.print(f"[red]gazetable devices: cannot write {out}: {exc.strerror or exc}[/]")
        raise typer.Exit(1) from None


@app.command("config")
def config_cmd(out: Path = typer.Option(..., "--out", help="Config TOML to write."), listing: Optional[Path] = ListingOpt,
               assign_: str = AssignOpt, rig: Optional[Path] = RigOpt,
               table_id: str = typer.Option("table1", "--table-id", help="The table's id (Zenoh keys)."),
               rig_file: Optional[str] = typer.Option(None, "--rig-file", help="`rig = ...` in the config (the wizard's rig)."),
               data_dir: Optional[str] = typer.Option(None, "--data-dir", help="`data_dir = ...` in the config."),
               by_path: bool = typer.Option(False, "--by-path", help="Name webcams by their /dev/v4l links, not the "
                                                                       "udev names of `devices udev`.")) -> None:
    """Write a starting config mapping the found devices to the rig's sensors."""
    a = _produce(out, listing, rig, assign_, "config", lambda a, r: config_toml(
        a, r, table_id=table_id, rig_path=rig_file, data_dir=data_dir, stable_names=not by_path))
    console.print(f"config for {', '.join([*a.webcams, *a.oaks] + (['eventbox'] if a.eventbox else []))} "
                  f"written to [bold]{out}[/]" + ("" if by_path else "; install the udev rules (`gazetable devices "
                                                                    "udev`) for its /dev/gazetable-* names"))


@app.command("udev")
def udev_cmd(out: Path = typer.Option(..., "--out", help="Rules file to write (then copy to /etc/udev/rules.d/)."),
             listing: Optional[Path] = ListingOpt, assign_: str = AssignOpt, rig: Optional[Path] = RigOpt) -> None:
    """Write udev rules giving the assigned webcams and the event box stable names (/dev/gazetable-*)."""
    _produce(out, listing, rig, assign_, "udev", lambda a, _r: rules_for(a, source=str(listing or "this machine")))
    console.print(f"rules written to [bold]{out}[/]; install: sudo cp {out} /etc/udev/rules.d/99-gazetable.rules && "
                  "sudo udevadm control --reload-rules && sudo udevadm trigger")
