"""Where a served frame's CPU goes: a sampling profile of ``facetrack serve`` under load.

Starts the service as deployed (``bench_service.start_server``), runs N live 25 fps sessions
of 640x480 JPEG (``bench_service.load``) and samples the whole server process tree with
py-spy (``pip install py-spy``; it is not a dependency of the package). Each sample is put in
one stage by its innermost recognised frame, per process role (event-loop process, compute
processes); the stage shares are scaled by the role's measured CPU time (``/proc``) and
divided by the frames served, so the table gives CPU milliseconds per served frame.

    .venv/bin/python bench/profile_service.py --sessions 12 --seconds 10
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_service as bs  # noqa: E402

#: (substring of a py-spy frame "function (file:line)", stage), tried innermost frame first.
RULES: list[tuple[str, str]] = [
    # compute process
    ("decode_payload", "decode"),
    ("_best_detection", "detect + initial fits"),
    ("Tracker.track", "track"),
    ("_map_faps", "FAPs"),
    ("encode_frame", "FBA"),
    ("FbaEncoder.tail", "FBA"),
    ("track_frame", "track_frame rest"),
    ("TrackingSession.track", "track_frame rest"),
    ("recv_bytes", "hop: channel read"),
    ("send_bytes", "hop: channel write"),
    ("_child_main", "hop: (un)pickle"),
    ("_wire", "hop: (un)pickle"),
    ("frame_reply_json", "reply JSON"),
    ("_detect_main", "hop: (un)pickle"),
    # event-loop process
    ("_Connection._reply", "reply JSON"),
    ("reply_text", "reply JSON"),
    ("pydantic", "reply JSON"),
    ("prometheus_client", "metrics"),
    ("unpack_frame", "frame header + checks"),
    ("check_payload", "frame header + checks"),
    ("_Child", "hop: channel (event loop)"),
    ("compute.py", "hop: channel (event loop)"),
    ("uvicorn/protocols/websockets", "WebSocket framing + socket I/O"),
    ("websockets/", "WebSocket framing + socket I/O"),
    ("starlette/", "ASGI glue"),
    ("fastapi/", "ASGI glue"),
    ("service/web/app.py", "session logic (app.py)"),
    ("asyncio/", "asyncio machinery"),
]


def stage_of(frames: list[str]) -> str:
    """The stage of one sample: the first rule matching its innermost frame upwards."""
    for f in reversed(frames):
        for key, stage in RULES:
            if key in f:
                return stage
    return "other"


def nice_of(pid: int) -> int:
    """A process's nice value (``/proc/PID/stat``), 0 when it is gone."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
    except (OSError, IndexError, ValueError):
        return 0


def children_of(pid: int) -> list[int]:
    """Direct children of ``pid``."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def parse(path: Path, server_pid: int, detect_pids: set[int]) -> dict[str, Counter[str]]:
    """Samples per stage, per role (event loop, compute, detection), from py-spy raw output."""
    roles: dict[str, Counter[str]] = {"event loop": Counter(), "compute": Counter(),
                                      "detection": Counter()}  # fmt: skip
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack:
            continue
        frames = stack.split(";")
        procs = [f for f in frames if f.startswith("process ")]
        pid = int(procs[-1].split()[1].split(":")[0]) if procs else 0
        role = ("event loop" if pid == server_pid else
                "detection" if pid in detect_pids else "compute")  # fmt: skip
        roles[role][stage_of([f for f in frames if not f.startswith("process ")])] += int(count)
    return roles


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=12)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=int, default=250, help="py-spy samples per second")
    ap.add_argument("--raw", type=Path, help="keep py-spy's raw output here")
    ap.add_argument("--compute", choices=["process", "inline"], default="process",
                    help="session host (FACETRACK_COMPUTE); inline runs in one worker here, "
                    "so its frames' stages show in the event-loop process")
    args = ap.parse_args()
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        print("py-spy is not installed (pip install py-spy)", file=sys.stderr)
        return 2
    jpegs = bs.load_jpegs(100)
    proc, port = bs.start_server(1, args.compute)
    raw = args.raw or Path(tempfile.mkdtemp(prefix="facetrack-prof-")) / "spy.txt"
    try:
        url = f"ws://127.0.0.1:{port}/v1/track"
        asyncio.run(bs.load(url, jpegs, 2, 2.0))  # warm the compute processes
        duration = int(args.seconds)
        sampler = subprocess.Popen(
            [spy, "record", "--subprocesses", "--nonblocking", "--format", "raw",
             "--rate", str(args.rate), "--duration", str(duration), "-o", str(raw),
             "--pid", str(proc.pid)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        time.sleep(0.5)
        kids = children_of(proc.pid)
        detect_pids = {k for k in kids if nice_of(k) > nice_of(proc.pid)}
        cpu_tree0, cpu_loop0 = bs.tree_cpu_seconds(proc.pid), bs.proc_cpu_seconds(proc.pid)
        cpu_det0 = sum(bs.proc_cpu_seconds(k) for k in detect_pids)
        st0, _ = bs.steal_fraction_since(None)
        r = asyncio.run(bs.load(url, jpegs, args.sessions, duration - 1.0))
        cpu_loop = bs.proc_cpu_seconds(proc.pid) - cpu_loop0
        cpu_det = sum(bs.proc_cpu_seconds(k) for k in detect_pids) - cpu_det0
        cpu_compute = bs.tree_cpu_seconds(proc.pid) - cpu_tree0 - cpu_loop - cpu_det
        _, steal = bs.steal_fraction_since(st0)
        sampler.wait(60)
    finally:
        proc.terminate()
        proc.wait(20)
    roles = parse(raw, proc.pid, detect_pids)
    n = max(1, r["done"])
    cpu = {"event loop": cpu_loop, "compute": cpu_compute, "detection": cpu_det}
    print(
        f"{args.sessions} sessions x 25 fps for {duration - 1:g} s: {r['done']} frames served, "
        f"{r['dropped']} dropped; load average {os.getloadavg()[0]:.2f}, steal {steal:.0%}; "
        f"server CPU {1000 * (cpu_loop + cpu_compute + cpu_det) / n:.2f} ms per served frame"
    )
    print()
    print("| process | stage | share of the process's samples | CPU ms per served frame |")
    print("|---|---|---|---|")
    for role, counts in roles.items():
        if not counts:
            continue
        total = sum(counts.values()) or 1
        for stage, k in counts.most_common():
            ms = 1000.0 * cpu[role] * k / total / n
            print(f"| {role} | {stage} | {k / total:.0%} | {ms:.3f} |")
        print(f"| {role} | **all** | 100% | **{1000.0 * cpu[role] / n:.3f}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
