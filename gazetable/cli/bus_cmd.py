"""``gazetable listen [KEYEXPR]``: print what arrives on a table's Zenoh keys."""

from __future__ import annotations

import json
import logging
import queue
import sys
import time
from typing import Any

import typer
import zenoh

from gazetable.service.bus.config import client_config

logger = logging.getLogger(__name__)


def _decode(payload: bytes) -> Any:
    try:
        return json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {"_raw": payload.decode("utf-8", errors="replace")}


def listen(
    keyexpr: str = typer.Argument("gazetable/**", help="Zenoh key expression to subscribe to."),
    connect: list[str] = typer.Option(["tcp/127.0.0.1:7447"], "--connect", "-c",
                                      help="Endpoint of the table (or a router); repeatable."),
    mode: str = typer.Option("peer", help="Zenoh mode of this listener: peer or client."),
    as_json: bool = typer.Option(False, "--json", help="One JSON object per line."),
    count: int = typer.Option(0, help="Exit after this many samples (0: run until Ctrl-C)."),
    timeout_s: float = typer.Option(0.0, "--timeout-s", help="Exit after this long (0: never)."),
    liveliness: bool = typer.Option(False, help="Watch liveliness tokens instead of data."),
) -> None:
    """Subscribe to KEYEXPR and print every sample (key, then payload)."""
    if mode not in ("peer", "client"):
        raise typer.BadParameter(f"--mode: {mode!r} is not peer or client")
    try:
        zenoh.KeyExpr(keyexpr)
    except Exception as exc:
        raise typer.BadParameter(f"KEYEXPR {keyexpr!r}: {exc}") from exc
    inbox: queue.Queue[tuple[str, str, bytes, int]] = queue.Queue()

    def on_sample(s: zenoh.Sample) -> None:
        inbox.put((str(s.key_expr), str(s.kind).rsplit(".", 1)[-1].lower(),
                   s.payload.to_bytes(), time.monotonic_ns()))

    seen = 0
    deadline = time.monotonic() + timeout_s if timeout_s > 0 else float("inf")
    with zenoh.open(client_config(connect, mode=mode)) as session:  # type: ignore[arg-type]
        if liveliness:
            sub = session.liveliness().declare_subscriber(keyexpr, on_sample, history=True)
        else:
            sub = session.declare_subscriber(keyexpr, on_sample)
        print(f"listening on {keyexpr} via {', '.join(connect)}", file=sys.stderr, flush=True)
        try:
            while (count <= 0 or seen < count) and time.monotonic() < deadline:
                try:
                    key, kind, payload, rx_ns = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                seen += 1
                if as_json:
                    print(json.dumps({"key": key, "kind": kind, "rx_ns": rx_ns,
                                      "payload": _decode(payload) if payload else None}),
                          flush=True)
                else:
                    print(f"{key} [{kind}] {payload.decode('utf-8', errors='replace')}",
                          flush=True)
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()


def register(app: typer.Typer) -> None:
    app.command("listen")(listen)
