"""Time from a signal to a run's exit, and the processes of the run left afterwards, per backend.

Each case starts a real ``probeflow-eval run`` in its own process group (as a terminal does), waits until it
has written some records, sends the signal and measures until the main process exits and until every process
of the run (its group and its descendants, snapshot before the signal) is gone.

    python benchmarks/interrupt_latency.py [--after 15]
        [--cases pool-sigint,pool-sigterm,serial-sigint,ray-sigint,pool-sigkill]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUN = ["--tasks", "reach-wall-v3,pick-place-wall-v3", "--episodes", "40", "--seeds", "0,1", "--solver", "euler:n=20"]
CASES = {  # name -> (extra run flags, signal, to the whole group?)
    "pool-sigint": (["--workers", "2"], signal.SIGINT, True),
    "pool-sigterm": (["--workers", "2"], signal.SIGTERM, False),
    "pool-second-sigint": (["--workers", "2"], signal.SIGINT, True),
    "serial-sigint": (["--workers", "1"], signal.SIGINT, True),
    "ray-sigint": (["--backend", "ray", "--workers", "2"], signal.SIGINT, True),
    "ray-sigterm": (["--backend", "ray", "--workers", "2"], signal.SIGTERM, False),
    "pool-sigkill": (["--workers", "2"], signal.SIGKILL, False),
}


def _stat(pid: int) -> tuple[str, int, int] | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1]), int(fields[2])


def run_processes(root: int) -> set[int]:
    live = {
        int(p.name): st
        for p in Path("/proc").iterdir()
        if p.name.isdigit() and (st := _stat(int(p.name))) and st[0] != "Z"
    }
    found = {pid for pid, st in live.items() if st[2] == root}
    frontier = {root}
    while frontier:
        frontier = {pid for pid, st in live.items() if st[1] in frontier} - found
        found |= frontier
    return found - {root}


def alive(pids: set[int]) -> set[int]:
    return {p for p in pids if (st := _stat(p)) is not None and st[0] != "Z"}


def measure(name: str, after: float, out: Path) -> tuple[str, int | None, float, float, int, int]:
    extra, sig, group = CASES[name]
    cmd = [sys.executable, "-m", "probeflow_eval.cli", "run", *RUN, *extra, "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    time.sleep(after)
    members = run_processes(proc.pid)
    t0 = time.monotonic()
    os.killpg(proc.pid, sig) if group else os.kill(proc.pid, sig)
    if name == "pool-second-sigint":
        time.sleep(0.2)
        os.killpg(proc.pid, sig)
    proc.wait(timeout=120)
    exited = time.monotonic() - t0
    while alive(members) and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    all_gone = time.monotonic() - t0
    records = len((out / "episodes.jsonl").read_text().splitlines()) if (out / "episodes.jsonl").exists() else 0
    return name, proc.returncode, exited, all_gone, len(alive(members | run_processes(proc.pid))), records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--after", type=float, default=15.0, help="seconds into the run to send the signal")
    parser.add_argument("--cases", default=",".join(CASES))
    args = parser.parse_args()
    print(f"`probeflow-eval run {' '.join(RUN)}` plus the case's flags; signal {args.after:.0f} s in")
    print(
        "| case | exit code | signal -> main exits (s) | signal -> every process gone (s) | processes left "
        "| records kept |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(","):
            row = measure(name, args.after, Path(tmp) / name)
            print(f"| {row[0]} | {row[1]} | {row[2]:.2f} | {row[3]:.2f} | {row[4]} | {row[5]} |", flush=True)


if __name__ == "__main__":
    main()
