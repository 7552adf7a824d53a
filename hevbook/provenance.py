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


def write_json(result: dict, path: str) -> None:
    """Write a result as indented JSON, atomically (a temporary file beside it, fsynced, then
    renamed over ``path``), so a reader never sees half a file.

    Args:
        result: a JSON-serialisable dict (a benchmark's result, for instance).
        path: the JSON file to write.
    """
    text = json.dumps(result, indent=2) + "\n"
    write_atomic(path, lambda f: f.write(text.encode()))
