"""Where a result came from: the commit of the code, the machine it ran on, and an atomic write.

Every measurement the project stores (a benchmark's JSON, a finished run of the experiment grid,
a trained checkpoint's history) records the commit and the machine beside its figures, so that
a number can be traced back to the code that made it. This module sits below the benchmarks,
the trainers and the command line, which all import it; it imports nothing of theirs.
"""

from __future__ import annotations

import json
import os
import platform
import time
from datetime import datetime, timezone

import numpy as np

from .data.format import write_atomic


def source_commit() -> str | None:
    """The git commit of the hevbook checkout this runs from (``+dirty`` with local changes),
    or ``None`` outside a git checkout."""
    import subprocess

    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty.strip() else "")


def machine_info() -> dict:
    """The machine a benchmark ran on: CPU model, cores, threads, versions, date."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import pymunk

    import hevbook
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "pymunk": pymunk.version, "hevbook": hevbook.__version__,
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def run_machine_info() -> dict:
    """:func:`machine_info` with torch beside it: its version and ``torch.get_num_threads()``
    (``None`` where torch is not installed)."""
    info = machine_info()
    try:
        import torch
    except ImportError:
        info.update(torch=None, torch_threads=None)
    else:
        info.update(torch=torch.__version__, torch_threads=torch.get_num_threads())
    return info


def _cpu_times() -> tuple[int, int, int] | None:
    """``(idle, total, cpus)`` jiffies of Linux's ``/proc/stat``, or ``None`` elsewhere."""
    try:
        with open("/proc/stat") as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    # user, nice, system, idle, iowait, irq, softirq, steal
    fields = [int(v) for v in lines[0].split()[1:9]]
    cpus = sum(1 for line in lines if line.startswith("cpu") and line[3:4].isdigit())
    return fields[3] + fields[4], sum(fields), cpus


def idle_cpus(window_s: float = 0.5) -> float:
    """How many CPUs sat idle over the next ``window_s`` seconds.

    On Linux it reads ``/proc/stat`` twice; elsewhere it is the cores less the 1-minute load
    average. The load average lags a finished process by minutes, so it is only the fallback:
    on a machine just freed it still counts the cores busy.

    Args:
        window_s: the measuring window, in seconds (positive).

    Returns:
        Idle CPUs, between 0 and the machine's count.

    Raises:
        ValueError: for a window that is not positive.
    """
    if isinstance(window_s, bool) or not isinstance(window_s, (int, float)) or not window_s > 0:
        raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
    before = _cpu_times()
    if before is None or before[2] == 0:
        cores = os.cpu_count() or 1
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
        return float(min(cores, max(0.0, cores - load)))
    time.sleep(window_s)
    after = _cpu_times()
    idle, total = after[0] - before[0], after[1] - before[1]
    return after[2] * idle / total if total > 0 else float(after[2])


def spare_threads(most: int = 2, window_s: float = 0.5) -> int:
    """Torch threads worth using now: the idle CPUs (:func:`idle_cpus`), rounded, at least one
    and at most ``most``. Threads that wait for each other at every operation beside a busy
    process are slower than one thread (``hevbook bench perception``).

    Args:
        most: the most threads to give (a positive integer).
        window_s: :func:`idle_cpus`'s window.

    Returns:
        A thread count for ``torch.set_num_threads``.

    Raises:
        ValueError: for ``most`` not a positive integer.
    """
    if isinstance(most, bool) or not isinstance(most, int) or most < 1:
        raise ValueError(f"most must be a positive integer, got {most!r}")
    return max(1, min(most, round(idle_cpus(window_s))))


def write_json(result: dict, path: str) -> None:
    """Write a result as indented JSON, atomically (a temporary file beside it, fsynced, then
    renamed over ``path``), so a reader never sees half a file.

    Args:
        result: a JSON-serialisable dict (a benchmark's result, for instance).
        path: the JSON file to write.
    """
    text = json.dumps(result, indent=2) + "\n"
    write_atomic(path, lambda f: f.write(text.encode()))
