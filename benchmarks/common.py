"""Shared helpers of the benchmark scripts: machine description and the RESULTS.md table."""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"


def machine() -> dict:
    """CPU model, core count, Python, MuJoCo and the GL backend of this machine."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import mujoco

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "gl": os.environ.get("MUJOCO_GL", ""),
    }


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time [s] of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def record(benchmark: str, result: dict, summary: str) -> None:
    """Print the JSON result and add a row to benchmarks/RESULTS.md (newest last)."""
    result = {
        "benchmark": benchmark,
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
        **result,
    }
    print(json.dumps(result, indent=2))
    m = result["machine"]
    where = f"{m['cpu']}, {m['cores']} cores, MuJoCo {m['mujoco']}, GL {m['gl']}"
    row = f"| {result['date'][:10]} | {benchmark} | {summary} | {where} |\n"
    if not RESULTS.exists():
        RESULTS.write_text(
            "# Benchmark results\n\nRows are appended by the scripts in this folder (newest last). "
            "Medians; ratios are measured within one run.\n\n"
            "| date | benchmark | result | machine |\n|---|---|---|---|\n"
        )
    with RESULTS.open("a") as f:
        f.write(row)
