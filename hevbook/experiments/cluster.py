"""Running a grid on a Ray cluster: ``hevbook experiment KIND --ray [ADDRESS]``.

`Ray <https://docs.ray.io>`_ is an optional extra (``pip install 'hevbook[cluster]'``); this
module imports it only when a grid is submitted, so ``import hevbook`` does not need it.

:func:`run_grid_on_ray` submits each unfinished run of a grid as one Ray task, asking for one
CPU a torch thread, and in the ``paper`` profile one GPU for the runs that train or run HEV-CVT
(the perception and closed-loop grids). Each task calls :func:`run_task` on a worker:

* it runs :func:`~hevbook.experiments.runner.execute` with the submitting checkout's work
  directory (an absolute path: on a file system all nodes share, a run retried on another node
  resumes from the checkpoint the dead attempt left; on a node's own disk it resumes there, and
  starts again elsewhere) and with a results directory of its own (``WORK/ray-results/ID``),
  seeded with the stored results the run reads (its own, and a closed-loop run's team and
  model), so the runner decides what to write exactly as it would in the submitting checkout;
* it sends back every file the runner wrote there, and the driver writes each one atomically
  into the submitting checkout's results directory, unless another run wrote that file since
  the task was submitted (the first result stands, as under the runner's file locks).

So results land in the checkout that submitted the grid even when the workers run on other
machines, and a worker needs no access to it. A run whose worker process or node dies (killed,
out of memory, a lost machine) is submitted again, up to ``retries`` times, and resumes from its
checkpoint; a run that raises an error is not (the same error would come again), and its
traceback is in the run's log, ``WORK/logs/ID.log`` on the node that ran it. Every attempt
appends a header line there, ``# ray {...}``: the attempt, the node, the worker's process id and
what the work directory already held (:func:`work_progress`).

Every node needs hevbook and its dependencies installed (the same commit: each result records
the commit of the code that made it). Ray's token authentication stays on: every process of the
cluster, the driver included, reads the same token (``RAY_AUTH_TOKEN_PATH``; see
`Ray's token authentication <https://docs.ray.io/en/latest/ray-security/token-auth.html>`_).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from datetime import datetime, timezone

from .grid import find_run
from .run_specs import LoopRun, MarlRun, PerceptionRun
from .runner import run_command, unfinished_runs
from .storage import (default_results_dir, default_work_dir, loop_models_dir, read_result,
                      result_path, run_log_path)

#: the install hint shown when Ray is missing.
INSTALL_HINT = "pip install 'hevbook[cluster]'"

#: how many times a run whose worker died is submitted again, unless told otherwise.
DEFAULT_RETRIES = 2


def require_ray():
    """The ``ray`` module.

    Raises:
        ImportError: Ray is not installed, with the command that installs it.
    """
    try:
        import ray
    except ImportError as err:
        raise ImportError(f"--ray needs Ray, an optional extra of hevbook: {INSTALL_HINT}") \
            from err
    return ray


def task_resources(run, threads: int = 1) -> dict:
    """The Ray resources one run's task asks for: a CPU a torch thread, and one GPU for the
    ``paper`` profile's perception and closed-loop runs (HEV-CVT at the paper's scale).

    Args:
        run: a run of a grid.
        threads: torch threads of the run.

    Returns:
        ``{"num_cpus": threads, "num_gpus": 0 or 1}``.

    Raises:
        ValueError: ``threads`` is not a positive integer.
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    gpu = run.profile == "paper" and isinstance(run, (PerceptionRun, LoopRun))
    return {"num_cpus": threads, "num_gpus": 1 if gpu else 0}


def result_files(run) -> list[str]:
    """The files under a results directory that a run reads before it decides what to write,
    relative to that directory: its result (and a seed-0 perception run's examples), and for a
    closed-loop run those of its team and of its model.

    Args:
        run: a run of a grid.

    Returns:
        Relative paths.
    """
    from .examples import examples_path

    if isinstance(run, LoopRun):
        models = loop_models_dir("")
        return ([result_path("", run)] + result_files(run.team)
                + [os.path.join(models, p) for p in result_files(run.perception)])
    files = [result_path("", run)]
    if isinstance(run, PerceptionRun) and run.seed == 0:
        files.append(examples_path("", run))
    return files


def read_files(directory: str, names) -> dict:
    """The contents of those of ``names`` (relative paths) that exist under ``directory``.

    Args:
        directory: a results directory.
        names: relative paths.

    Returns:
        ``{relative path: bytes}``.
    """
    out = {}
    for name in names:
        path = os.path.join(directory, name)
        if os.path.isfile(path):
            with open(path, "rb") as f:
                out[name] = f.read()
    return out


def _checked_name(name: str) -> str:
    """``name`` if it is a plain relative path inside a directory, else a ``ValueError``."""
    norm = os.path.normpath(name)
    if os.path.isabs(name) or norm == "." or norm.startswith(os.pardir + os.sep) \
            or norm == os.pardir:
        raise ValueError(f"a result file must be a relative path inside the results "
                         f"directory, got {name!r}")
    return norm


def store_files(results_dir: str, files: dict, before: dict) -> list[str]:
    """Write the files a task sent back into the results directory, each atomically, except
    those that changed there since the task was submitted (another run wrote them: the first
    one stands).

    Args:
        results_dir: the submitting checkout's results directory.
        files: ``{relative path: bytes}`` the task wrote.
        before: ``{relative path: bytes}`` those files held when the task was submitted (a
            missing key: the file did not exist).

    Returns:
        The relative paths written.

    Raises:
        ValueError: a path that is absolute or leaves the results directory.
    """
    from ..data.format import write_atomic

    written = []
    for name, data in sorted(files.items()):
        name = _checked_name(name)
        path = os.path.join(results_dir, name)
        now = read_files(results_dir, [name]).get(name)
        if now != before.get(name):
            continue
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        write_atomic(path, lambda f, data=data: f.write(data))
        written.append(name)
    return written


def work_progress(run, work_dir: str) -> dict:
    """What the work directory already holds of a run: how far a retried attempt resumes from.

    Args:
        run: a run of a grid.
        work_dir: the work directory.

    Returns:
        For a MARL run ``{"agent_steps": N}`` (the last logged update with a checkpoint, 0 for
        none); for a perception run ``{"dataset": bool, "checkpoint": bool, "trained": bool}``;
        for a closed-loop run ``{"team": {...}, "model": {...}}``.
    """
    from ..data.format import MANIFEST_NAME
    from ..marl.poca import CHECKPOINT, LOG
    from ..perception.train import CHECKPOINT_NAME, METRICS_NAME
    from .storage import dataset_dir

    out = os.path.join(work_dir, run.id)
    if isinstance(run, LoopRun):
        return {"team": work_progress(run.team, work_dir),
                "model": work_progress(run.perception, work_dir)}
    if isinstance(run, MarlRun):
        steps = 0
        if os.path.isfile(os.path.join(out, CHECKPOINT)) and os.path.isfile(
                os.path.join(out, LOG)):
            with open(os.path.join(out, LOG)) as f:
                rows = [line.split(",") for line in f.read().splitlines() if line]
            try:
                steps = int(float(rows[-1][rows[0].index("agent_steps")])) if len(rows) > 1 else 0
            except (ValueError, IndexError):  # a log this reader does not know: say nothing
                steps = 0
        return {"agent_steps": steps}
    manifest = os.path.join(dataset_dir(work_dir, run.dataset), MANIFEST_NAME)
    complete = False
    if os.path.isfile(manifest):
        with open(manifest) as f:
            complete = bool(json.load(f).get("complete"))
    return {"dataset": complete, "checkpoint": os.path.isfile(os.path.join(out, CHECKPOINT_NAME)),
            "trained": os.path.isfile(os.path.join(out, METRICS_NAME))}


def _node_address() -> str:
    """The address of the Ray node this runs on (the host name outside Ray)."""
    import socket
    import sys

    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return ray.util.get_node_ip_address()
    return socket.gethostname()


def run_task(kind: str, profile: str, run_id: str, work_dir: str, inputs: dict,
             threads: int = 1, attempt: int = 1) -> dict:
    """Run one run of a grid on this machine into a results directory of its own, and return
    what it wrote (the body of a Ray task; plain Python, callable without Ray).

    Args:
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.
        profile: the grid's profile.
        run_id: the run's id.
        work_dir: the work directory (checkpoints, datasets, logs), absolute.
        inputs: ``{relative path: bytes}`` of the stored results the run reads
            (:func:`result_files`), copied into its results directory first.
        threads: torch threads.
        attempt: which attempt at the run this is (1 for the first).

    Returns:
        ``{"files": {relative path: bytes}, "node", "pid", "attempt", "found", "seconds"}``:
        the files the runner wrote or changed, where it ran, and what the work directory held
        when it started (:func:`work_progress`).
    """
    import contextlib

    from .runner import execute

    run = find_run(kind, profile, run_id)
    started = time.perf_counter()
    header = {"attempt": attempt, "node": _node_address(), "pid": os.getpid(),
              "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "found": work_progress(run, work_dir)}
    log_path = run_log_path(work_dir, run)
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    # the run's own results directory, in the work directory: a killed attempt's is removed
    # by the next one
    scratch = os.path.join(work_dir, "ray-results", run.id)
    shutil.rmtree(scratch, ignore_errors=True)
    os.makedirs(scratch)
    try:
        for name, data in inputs.items():
            path = os.path.join(scratch, _checked_name(name))
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "wb") as f:
                f.write(data)
        with open(log_path, "a") as log:
            log.write(f"# ray {json.dumps(header)}\n")
            log.flush()
            try:
                with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                    execute(kind, profile, run_id, work_dir, scratch, threads=threads,
                            command=" ".join(run_command(run, work_dir, None, threads)))
            except BaseException:
                import traceback

                log.write(traceback.format_exc())
                raise
        files = {}
        for root, _, names in os.walk(scratch):
            for name in names:
                rel = os.path.relpath(os.path.join(root, name), scratch)
                with open(os.path.join(root, name), "rb") as f:
                    data = f.read()
                if inputs.get(rel) != data:
                    files[rel] = data
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return dict(header, files=files, seconds=time.perf_counter() - started)


def _retryable(error) -> bool:
    """Whether a task's error means its worker or node died (submit it again) rather than the
    run raising an error or being cancelled."""
    import ray.exceptions as rex

    if isinstance(error, (rex.RayTaskError, rex.TaskCancelledError, rex.RuntimeEnvSetupError,
                          rex.TaskUnschedulableError)):
        return False
    return isinstance(error, rex.RayError)


def _error_line(error) -> str:
    """One line for a task's error: the run's own exception where Ray wrapped one."""
    cause = getattr(error, "cause", None)
    shown = cause if isinstance(cause, BaseException) else error
    lines = [line for line in str(shown).splitlines() if line.strip()] or [""]
    return f"{type(shown).__name__}: {lines[0].strip()}"


def run_grid_on_ray(kind: str, profile: str, address: str | None = None,
                    only: str | None = None, work_dir: str | None = None,
                    results_dir: str | None = None, threads: int = 1,
                    retries: int = DEFAULT_RETRIES, progress: bool = True) -> dict:
    """Run every unfinished run of a grid as Ray tasks and store their results here.

    Args:
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.
        profile: the grid's profile.
        address: the cluster (``HOST:PORT`` of its head, ``auto``, ``ray://HOST:PORT``); ``None``:
            ``$RAY_ADDRESS``, else the cluster last started on this machine, else a new one here.
        only: a glob on run ids, or ``None`` for all.
        work_dir: the work directory (default
            :func:`~hevbook.experiments.storage.default_work_dir`), passed to the workers as an
            absolute path.
        results_dir: the results directory the results land in (default
            :func:`~hevbook.experiments.storage.default_results_dir`).
        threads: torch threads (and Ray CPUs) per run.
        retries: how many times a run whose worker or node died is submitted again.
        progress: a progress bar over the runs.

    Returns:
        ``{"finished": [ids], "failed": {id: error}, "skipped": [ids already done],
        "retried": {id: attempts after the first}, "nodes": {node: runs finished there},
        "seconds": wall-clock seconds from submission to the last result}``.

    Raises:
        ValueError: bad ``threads`` or ``retries``.
        ImportError: Ray is not installed.
    """
    from tqdm import tqdm

    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be a non-negative integer, got {retries!r}")
    work_dir = os.path.abspath(work_dir or default_work_dir(profile))
    results_dir = results_dir or default_results_dir(profile)
    pending, skipped = unfinished_runs(kind, profile, results_dir, only)
    resources = {run.id: task_resources(run, threads) for run in pending}
    ray = require_ray()
    finished, failed, retried, nodes = [], {}, {}, {}
    if not pending:
        return {"finished": finished, "failed": failed, "skipped": skipped,
                "retried": retried, "nodes": nodes, "seconds": 0.0}
    ray.init(address=address, log_to_driver=False)
    remote = ray.remote(max_retries=0, max_calls=1)(run_task)
    active = {}  # object ref -> (run, attempt, inputs)
    started = time.perf_counter()

    def submit(run, attempt):
        inputs = read_files(results_dir, result_files(run))
        ref = remote.options(name=run.id, **resources[run.id]).remote(
            kind, profile, run.id, work_dir, inputs, threads, attempt)
        active[ref] = (run, attempt, inputs)

    bar = tqdm(total=len(pending) + len(skipped), initial=len(skipped),
               desc=f"{kind} grid ({profile}) on Ray", unit="run", disable=not progress,
               dynamic_ncols=True)

    def collect(ref):
        run, attempt, inputs = active.pop(ref)
        try:
            out = ray.get(ref)
        except Exception as error:  # noqa: BLE001 -- Ray's errors, sorted below
            if _retryable(error) and attempt <= retries:
                bar.write(f"{run.id}: {_error_line(error)}; submitting it again "
                          f"(attempt {attempt + 1} of {retries + 1}, from its checkpoint)")
                retried[run.id] = attempt
                submit(run, attempt + 1)
                return
            failed[run.id] = (_error_line(error) + f" (log: {run_log_path(work_dir, run)} on "
                              f"the node that ran it)")
            bar.write(f"{run.id} failed: {failed[run.id]}")
        else:
            nodes[out["node"]] = nodes.get(out["node"], 0) + 1
            store_files(results_dir, out["files"], inputs)
            if read_result(results_dir, run) is not None:
                finished.append(run.id)
            else:
                failed[run.id] = "the task finished without a result for the run"
                bar.write(f"{run.id} failed: {failed[run.id]}")
        bar.update(1)

    try:
        for run in pending:
            submit(run, 1)
        while active:
            ready, _ = ray.wait(list(active), num_returns=1, timeout=1.0)
            for ref in ready:
                collect(ref)
    except KeyboardInterrupt:  # cancel the tasks: each run checkpoints as it stops
        for ref in list(active):
            ray.cancel(ref)
        ready = ray.wait(list(active), num_returns=len(active), timeout=120)[0] \
            if active else []
        for ref in ready:
            run, attempt, inputs = active.pop(ref)
            try:
                out = ray.get(ref)
            except Exception:  # noqa: BLE001 -- cancelled, as asked
                continue
            store_files(results_dir, out["files"], inputs)
        raise
    finally:
        bar.close()
        ray.shutdown()
    return {"finished": finished, "failed": failed, "skipped": skipped, "retried": retried,
            "nodes": nodes, "seconds": time.perf_counter() - started}
