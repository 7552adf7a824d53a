#!/usr/bin/env python
"""Cell timings of a book build: how long each chapter and each of its cells took to execute.

Jupyter Book 1 executes the chapters through myst-nb, which asks nbclient for no timing
(``record_timing=False`` in every execution mode of myst-nb 1.4), so the executed notebooks in
``_build/jupyter_execute`` say nothing of where the time went. This script measures inside the
kernel instead, without touching the build or the notebooks:

``hook LOGDIR``
    writes an IPython start-up file into ``LOGDIR/ipython`` and prints that directory. Exported as
    ``IPYTHONDIR`` before ``jupyter-book build``, it makes every kernel of the build time each cell
    it runs (IPython's ``pre_run_cell`` and ``post_run_cell`` events) and write the timings to
    ``LOGDIR/cells/PID.json``, one file per kernel, rewritten atomically after every cell.
``report SOURCE... [--notebooks DIR] [--max-cell S] [--max-chapter S] [--max-total S]``
    prints each chapter's time (its cells' execution added up), its slowest cell, and the
    slowest cells of the whole build. A SOURCE is a ``LOGDIR`` written by the hook (its kernels are
    matched to chapters by their cells' source in the notebooks of ``--notebooks``, default
    ``book``), or an executed notebook that carries nbclient's ``execution`` timestamps (what
    ``jupyter nbconvert --execute`` writes). With a limit given, any chapter or cell over it makes
    the exit status 1.

In ``.ci/run``:

    export IPYTHONDIR=$(python .ci/cell_times.py hook _build/cell_times)
    jupyter-book build --all -W -n --keep-going .
    python .ci/cell_times.py report _build/cell_times

For one chapter on its own:

    jupyter nbconvert --to notebook --execute --output /tmp/ch4.ipynb book/04_learning_to_cooperate.ipynb
    python .ci/cell_times.py report /tmp/ch4.ipynb
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from datetime import datetime
from pathlib import Path

STARTUP_NAME = "00-hevbook-cell-times.py"

# Runs in every kernel started with IPYTHONDIR pointing at the hook's directory. It defines one
# function, calls it and deletes it, so the notebooks' namespace is left as it was.
STARTUP_SOURCE = '''\
def _hevbook_cell_times(log_dir):
    import json, os, tempfile, time

    os.makedirs(log_dir, exist_ok=True)
    path = os.path.join(log_dir, f"{os.getpid()}.json")
    record = {"pid": os.getpid(), "cwd": os.getcwd(), "cells": []}
    started = {}

    def before(info):
        started.update(source=info.raw_cell, start=time.time(), clock=time.perf_counter())

    def after(result):
        if not started:
            return
        record["cells"].append({"source": started["source"], "start": started["start"],
                                "seconds": time.perf_counter() - started["clock"],
                                "ok": bool(result.success)})
        started.clear()
        fd, tmp = tempfile.mkstemp(dir=log_dir, prefix=".tmp-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(record, f)
        os.replace(tmp, path)

    shell = get_ipython()
    shell.events.register("pre_run_cell", before)
    shell.events.register("post_run_cell", after)


_hevbook_cell_times(LOG_DIR)
del _hevbook_cell_times
'''


def write_hook(log_dir: Path) -> Path:
    """Write the IPython start-up file that times every cell into ``log_dir/cells``.

    Args:
        log_dir: where the timings go; created if missing.

    Returns:
        The directory to export as ``IPYTHONDIR``.
    """
    log_dir = log_dir.resolve()
    ipython_dir = log_dir / "ipython"
    startup = ipython_dir / "profile_default" / "startup"
    startup.mkdir(parents=True, exist_ok=True)
    source = STARTUP_SOURCE.replace("LOG_DIR", repr(str(log_dir / "cells")))
    tmp = startup / f".{STARTUP_NAME}.tmp"
    tmp.write_text(source)
    os.replace(tmp, startup / STARTUP_NAME)
    return ipython_dir


def _code_sources(notebook: Path) -> list[str]:
    cells = json.loads(notebook.read_text())["cells"]
    return ["".join(c["source"]) if isinstance(c["source"], list) else c["source"]
            for c in cells if c["cell_type"] == "code"]


def _chapters_from_log(log_dir: Path, notebooks: Path) -> list[dict]:
    """The hook's kernels as chapters: each kernel matched to the notebook whose cells it ran."""
    cells_dir = log_dir / "cells"
    if not cells_dir.is_dir():
        raise SystemExit(f"error: {log_dir} holds no cells/ directory; allowed: a LOGDIR written "
                         f"by `cell_times.py hook LOGDIR` and a build run with its IPYTHONDIR")
    if not notebooks.is_dir():
        raise SystemExit(f"error: --notebooks {notebooks} is not a directory; allowed: the "
                         f"directory of the chapters' notebooks (book)")
    sources = {nb: _code_sources(nb) for nb in sorted(notebooks.rglob("*.ipynb"))
               if ".ipynb_checkpoints" not in nb.parts}
    chapters = []
    for path in sorted(cells_dir.glob("*.json")):
        record = json.loads(path.read_text())
        ran = [c["source"] for c in record["cells"]]
        # the notebook whose code cells begin with the ones this kernel ran (all of them when the
        # chapter finished; fewer when a cell failed and stopped it)
        matches = [nb for nb, src in sources.items() if ran and src[:len(ran)] == ran]
        names = {nb.name for nb in matches}  # a chapter and its executed copy count as one
        name = names.pop() if len(names) == 1 else f"kernel {record['pid']} (unmatched)"
        chapters.append({"name": name, "complete": bool(matches) and len(ran) == len(
            sources[matches[0]]) and all(c["ok"] for c in record["cells"]),
            "cells": [{"index": i, "seconds": c["seconds"], "start": c["start"],
                       "first_line": _first_line(c["source"])}
                      for i, c in enumerate(record["cells"])]})
    return chapters


def _chapter_from_notebook(path: Path) -> dict:
    """An executed notebook's nbclient timestamps as one chapter."""
    cells = [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]
    timed = []
    for i, cell in enumerate(cells):
        execution = cell.get("metadata", {}).get("execution", {})
        begin = execution.get("iopub.execute_input") or execution.get("shell.execute_reply.started")
        end = execution.get("shell.execute_reply") or execution.get("iopub.status.idle")
        if begin and end:
            t0, t1 = (datetime.fromisoformat(t.replace("Z", "+00:00")) for t in (begin, end))
            source = cell["source"] if isinstance(cell["source"], str) else "".join(cell["source"])
            timed.append({"index": i, "seconds": (t1 - t0).total_seconds(),
                          "start": t0.timestamp(), "first_line": _first_line(source)})
    if not timed:
        raise SystemExit(f"error: {path} has no cell with nbclient's execution timestamps; "
                         f"allowed: a notebook executed with record_timing (nbconvert --execute)")
    return {"name": path.name, "complete": len(timed) == len(cells), "cells": timed}


def _first_line(source: str) -> str:
    lines = [line for line in source.splitlines() if line.strip()]
    return (lines[0] if lines else "")[:60]


def report(chapters: list[dict], limits: dict[str, float | None], out=sys.stdout) -> bool:
    """Print the chapters' and the slowest cells' times; say whether every limit held.

    Args:
        chapters: from :func:`_chapters_from_log` or :func:`_chapter_from_notebook`.
        limits: ``cell``, ``chapter`` and ``total`` in seconds (``None``: no limit).
        out: where to print.

    Returns:
        True if no chapter, cell or the total is over its limit.
    """
    ok = True
    chapters = sorted(chapters, key=lambda c: min((x["start"] for x in c["cells"]), default=0))
    print(f"{'chapter':<36} {'cells':>5} {'seconds':>8}   slowest cell", file=out)
    total = 0.0
    for ch in chapters:
        seconds = sum(c["seconds"] for c in ch["cells"])
        total += seconds
        slow = max(ch["cells"], key=lambda c: c["seconds"], default=None)
        flag = "" if ch["complete"] else "  (incomplete)"
        if limits["chapter"] is not None and seconds > limits["chapter"]:
            flag += f"  OVER {limits['chapter']:g} s"
            ok = False
        slowest = f"[{slow['index']}] {slow['seconds']:.1f} s" if slow else "-"
        print(f"{ch['name']:<36} {len(ch['cells']):>5} {seconds:8.1f}   {slowest}{flag}",
              file=out)
    flag = ""
    if limits["total"] is not None and total > limits["total"]:
        flag, ok = f"  OVER {limits['total']:g} s", False
    print(f"{'all chapters':<36} {sum(len(c['cells']) for c in chapters):>5} {total:8.1f}"
          f"   ({total / 60:.1f} min of cell execution){flag}", file=out)
    cells = sorted(((c, ch["name"]) for ch in chapters for c in ch["cells"]),
                   key=lambda x: -x[0]["seconds"])
    print("\nslowest cells (code cells numbered from 0):", file=out)
    for cell, name in cells[:10]:
        flag = ""
        if limits["cell"] is not None and cell["seconds"] > limits["cell"]:
            flag = f"  OVER {limits['cell']:g} s"
        print(f"  {cell['seconds']:7.1f} s  {name} [{cell['index']}]  {cell['first_line']}{flag}",
              file=out)
    if limits["cell"] is not None and any(c["seconds"] > limits["cell"] for c, _ in cells):
        ok = False
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    hook = sub.add_parser("hook", help="write the timing start-up file; print the IPYTHONDIR")
    hook.add_argument("log_dir", type=Path)
    rep = sub.add_parser("report", help="print chapter and cell times")
    rep.add_argument("sources", type=Path, nargs="+",
                     help="a LOGDIR of the hook, or an executed notebook with nbclient timings")
    rep.add_argument("--notebooks", type=Path, default=Path("book"),
                     help="where the chapters' notebooks are (default: book)")
    for name in ("cell", "chapter", "total"):
        rep.add_argument(f"--max-{name}", type=float, default=None, metavar="S",
                         help=f"fail if any {name} took longer than S seconds"
                         if name != "total" else "fail if all chapters took longer than S")
    args = parser.parse_args(argv)
    if args.command == "hook":
        print(write_hook(args.log_dir))
        return 0
    chapters = []
    for source in args.sources:
        if source.is_dir():
            chapters += _chapters_from_log(source, args.notebooks)
        elif source.suffix == ".ipynb" and source.is_file():
            chapters.append(_chapter_from_notebook(source))
        else:
            raise SystemExit(f"error: {source} is neither a directory nor an .ipynb file")
    if not chapters:
        raise SystemExit(f"error: no timings found in {', '.join(map(str, args.sources))}")
    limits = {"cell": args.max_cell, "chapter": args.max_chapter, "total": args.max_total}
    return 0 if report(chapters, limits) else 1


if __name__ == "__main__":
    sys.exit(main())
