"""Benchmark results as data: one JSON file per benchmark under ``benchmarks/results/``.

    from results import write_result
    write_result("render_cost", figures)   # benchmarks/results/render_cost.json

Each file holds the figures with what produced them: the command line, the
git commit (and whether the tree had uncommitted changes), the UTC date, the
machine (CPU, cores, torch threads, Python, torch) and the benchmark's own
figures. Written atomically (a temporary file, then a rename).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, cwd=RESULTS.parent, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def machine() -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__, "platform": platform.platform()}


def write_result(name: str, figures: dict, command: list[str] | None = None) -> Path:
    """Write ``benchmarks/results/<name>.json`` and return its path."""
    status = _git("status", "--porcelain")
    record = {
        "benchmark": name,
        "command": " ".join(["python", *(command if command is not None else sys.argv)]),
        "commit": _git("rev-parse", "HEAD"),
        "uncommitted_changes": bool(status) if status is not None else None,
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
        "figures": figures,
    }
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, path)
    return path
