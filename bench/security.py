"""Security of a running ``gazetable demo`` on the twin, measured from outside (issue 17).

The twin scenario is pre-rendered once (cached under the data directory's ``twin_cache``) and
``gazetable demo --replay`` serves it with its dashboard on free loopback ports. Then:

1. ``viser_direct_bytes``: every listening socket of the demo's process (from its own
   ``/proc/<pid>/net`` and fd inodes) gets a viser WebSocket handshake without a login, with and
   without a foreign Origin, for ``--probe-s`` each; the bytes received, summed. Baseline: the
   same probe through the logged-in proxy (the scene a login gets).
2. ``cross_origin_bytes``: a WebSocket to the proxy carrying a valid session cookie but a
   foreign Origin (what a page of another origin in the therapist's browser would open), plus
   one to viser's port with that Origin. Baseline: the same cookie with the page's own Origin.
3. ``share_url_opened``: a ``ShareUrlRequest`` sent through the logged-in proxy: 1 if viser's
   share-URL handler saw it (its own line or gazetable's refusal line in the demo's output, or
   a ``ShareUrlUpdated`` back), else 0. Baseline: the proxy's count of dropped ShareUrlRequests.
4. ``address_burst_blocked``: 12 wrong passwords for 12 user names from one address (rotating
   X-Forwarded-For): 1 when the attempts after the 10th are answered 429 before any password
   check and an untouched account's right password logs in once Retry-After has passed.
   Figures: failures before the first 429, the wait asked for.
5. ``admin_routes_open_to_therapist``: every admin-tagged operation of the OpenAPI document
   called by a therapist with harmless parameters; the count not refused. Baseline: the same
   sweep by an admin (refused: 0 expected) and the number of admin operations.

Last line: JSON with those five keys (goals 0, 0, 0, 1, 0) and the baselines.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import asyncio  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from gazetable.core.models import default_data_dir  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.session import cached_session  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.netprobe import (Listener, admin_sweep, camera_message, decode_viser_frame, handshake_bytes,  # noqa: E402
                            listening_sockets, logged_in, login_burst, proxy_frames, running_demo, viser_message)

FOREIGN = "http://127.0.0.1:1"  # a page of another loopback origin


async def _sockets(demo, sockets: list[Listener], cookie: str, probe_s: float) -> dict[str, int]:
    proxy = Listener("tcp", "127.0.0.1", demo.web_port)
    viser = [s for s in sockets if s.port not in (demo.web_port, demo.zenoh_port)]
    login = {"Cookie": f"gt_session={cookie}"}
    direct = 0
    for s in sockets:
        for origin in (None, FOREIGN):
            direct += await handshake_bytes(s, seconds=probe_s, origin=origin)
    cross = await handshake_bytes(proxy, seconds=probe_s, origin=FOREIGN, headers=login, path="/dashboard")
    for s in viser:
        cross += await handshake_bytes(s, seconds=probe_s, origin=FOREIGN, headers=login)
    same = await handshake_bytes(proxy, seconds=probe_s, origin=demo.url.rstrip("/"), headers=login,
                                 path="/dashboard")
    with_login = await handshake_bytes(proxy, seconds=probe_s, headers=login, path="/dashboard")
    return {"direct": direct, "cross": cross, "same_origin": same, "with_login": with_login,
            "viser_sockets": len(viser)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a 1 s render (5 fps) and 1 s probes (done in under 60 s)")
    ap.add_argument("--scenario", default="demo", help="twin scenario the demo replays")
    ap.add_argument("--rig", type=Path, default=None, help="rig file (default: the embedded default rig)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probe-s", type=float, default=None, help="seconds each WebSocket probe listens")
    args = ap.parse_args()
    probe_s = args.probe_s or (1.0 if args.quick else 3.0)
    rig = load_rig(args.rig) if args.rig else default_rig()
    t0 = time.monotonic()
    session = cached_session(args.scenario, rig=rig, seed=args.seed, seconds=1.0 if args.quick else 10.0,
                             fps=5.0 if args.quick else 10.0, cache_dir=default_data_dir() / "twin_cache")
    print(f"twin session {session.name} ready in {time.monotonic() - t0:.1f} s")
    with tempfile.TemporaryDirectory(prefix="gz-security-") as tmp, \
            running_demo(session, Path(tmp), rig=args.rig) as demo:
        sockets = listening_sockets(demo.proc.pid)
        print(f"demo pid {demo.proc.pid} listens on {len(sockets)} socket(s): {', '.join(map(str, sockets))}")
        with logged_in(demo.url, "therapist", demo.password) as admin:
            assert admin.post("/users", json={"name": "bench_ther", "password": "bench therapist pw"}).status_code == 201
            cookie = admin.cookies["gt_session"]
            ws = asyncio.run(_sockets(demo, sockets, cookie, probe_s))
            mark = len(demo.out.text())
            frames = asyncio.run(proxy_frames(demo.url, cookie, [camera_message(), viser_message("ShareUrlRequest")],
                                              seconds=probe_s))
            updated = any(m["type"] == "ShareUrlUpdated" for f in frames for m in decode_viser_frame(f))
            said = demo.out.text()[mark:]
            share_opened = int(updated or "Share URL" in said or "share-URL request" in said)
            with logged_in(demo.url, "bench_ther", "bench therapist pw") as ther:
                sweep = admin_sweep(admin, ther)
            counts = admin.get("/admin/security").json()
        burst = login_burst(demo.url, attempts=12)
        codes = [r.status_code for r in burst]
        free = codes.index(429) if 429 in codes else len(codes)
        retry_s = int(burst[-1].headers.get("retry-after", "0"))
        time.sleep(retry_s)
        t_login = time.monotonic()
        with logged_in(demo.url, "bench_ther", "bench therapist pw"):
            pass
        blocked = int(codes[10:] == [429, 429] and codes[:10] == [401] * 10)
    print(f"viser handshakes without a login on {len(sockets)} socket(s): {ws['direct']} bytes "
          f"(baseline, through the proxy with a login: {ws['with_login']} bytes; ratio "
          f"{ws['direct'] / max(ws['with_login'], 1):.3f})")
    print(f"foreign Origin with a valid cookie (proxy + {ws['viser_sockets']} viser port): {ws['cross']} bytes "
          f"(baseline, same Origin: {ws['same_origin']} bytes; ratio {ws['cross'] / max(ws['same_origin'], 1):.3f})")
    print(f"ShareUrlRequest through the proxy reached viser: {share_opened} "
          f"(dropped by the proxy: {counts.get('dashboard proxy', {}).get('ShareUrlRequest', 0)})")
    print(f"login burst of 12 names from one address: {codes}; {free} failures before 429, Retry-After {retry_s} s; "
          f"right password after the wait: logged in in {time.monotonic() - t_login:.2f} s")
    print(f"admin routes open to a therapist: {len(sweep['open_to_therapist'])} of {len(sweep['admin_ops'])} "
          f"(baseline, refused to an admin: {len(sweep['refused_admin'])}; {sweep['operations']} operations swept)")
    print(f"refusal counts by reason: {json.dumps(counts, sort_keys=True)}")
    print(json.dumps({"viser_direct_bytes": ws["direct"], "cross_origin_bytes": ws["cross"],
                      "share_url_opened": share_opened, "address_burst_blocked": blocked,
                      "admin_routes_open_to_therapist": len(sweep["open_to_therapist"]),
                      "baseline_login_bytes": ws["with_login"], "baseline_same_origin_bytes": ws["same_origin"],
                      "admin_routes": len(sweep["admin_ops"]), "listening_sockets": len(sockets)}))


if __name__ == "__main__":
    main()
