"""Where a grid's files go and how they are written: the work and results directories, one
JSON result file per finished run (written atomically), the lock that runs sharing a file wait
on, and the datasets the perception runs share (recorded once, checked against their spec when
found).

Both directories can be chosen:

* the work directory (default ``runs/experiments/PROFILE``): datasets under ``data/``, training
  runs (checkpoints, logs) under the run's id, a log file per run under ``logs/``;
* the results directory (default ``results/experiments/PROFILE``): one JSON file per finished
  run, ``ID.json``, holding the run's config, the commit and command that made it, its metrics,
  its baselines and its compute, small enough to commit; the closed loop's perception models'
  results under ``loop-models/``.
"""

from __future__ import annotations

import contextlib
import json
import os

#: a result file's schema version (bump when its fields change meaning).
RESULT_VERSION = 1


def default_work_dir(profile: str) -> str:
    """``runs/experiments/PROFILE``: checkpoints, datasets and logs of a grid.

    Args:
        profile: the grid's profile.
    """
    return os.path.join("runs", "experiments", profile)


def default_results_dir(profile: str) -> str:
    """``results/experiments/PROFILE``: the result files of a grid's finished runs.

    Args:
        profile: the grid's profile.
    """
    return os.path.join("results", "experiments", profile)


def result_path(results_dir: str, run) -> str:
    """Where a run's result file goes: ``RESULTS_DIR/ID.json``.

    Args:
        results_dir: the results directory.
        run: a :class:`~hevbook.experiments.run_specs.PerceptionRun` or
            :class:`~hevbook.experiments.run_specs.MarlRun`.
    """
    return os.path.join(results_dir, run.id + ".json")


def read_result(results_dir: str, run) -> dict | None:
    """The stored result of a run, or ``None`` when it has not finished (or was made by a run
    of another config: a changed grid runs again).

    Args:
        results_dir: the results directory.
        run: the run.
    """
    path = result_path(results_dir, run)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        result = json.load(f)
    return result if result.get("run") == plain_json(run.to_dict()) else None


def plain_json(value):
    """``value`` as standard JSON gives it back: tuples as lists, NaN and infinities (no
    successful episode, say) as ``None``.

    Args:
        value: a result, or any part of one (dicts, lists, tuples, numbers, numpy scalars).

    Returns:
        The same value in plain Python types, as ``json.load`` would read it back.
    """
    import math

    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_json(v) for v in value]
    if hasattr(value, "item"):  # numpy scalars
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str, obj: dict) -> None:
    """Write a result as JSON, atomically (a reader never sees half a file): values as
    :func:`plain_json` gives them, NaN refused.

    Args:
        path: the file (its directory is made if missing).
        obj: the result.
    """
    from ..data.format import write_atomic

    text = json.dumps(plain_json(obj), indent=1, allow_nan=False) + "\n"
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    write_atomic(path, lambda f: f.write(text.encode()))


@contextlib.contextmanager
def file_lock(path: str):
    """An exclusive lock on ``path`` (made if missing): runs that share a dataset wait for the
    one recording it, on this machine or on a shared file system.

    Args:
        path: the lock file.
    """
    import fcntl

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def dataset_dir(work_dir: str, spec) -> str:
    """Where a grid's dataset is recorded: ``WORK/data/NAME``.

    Args:
        work_dir: the work directory.
        spec: the :class:`~hevbook.experiments.run_specs.DatasetSpec`.

    Returns:
        The dataset directory.
    """
    return os.path.join(work_dir, "data", spec.name)


def ensure_dataset(spec, work_dir: str, progress: bool = False) -> str:
    """Record a grid's dataset unless it is complete already (resuming a partial recording).

    A complete dataset found there (recorded by another process, or placed there by hand) must
    have been recorded as the spec says: the same env, options, policy, seeds, episodes, image
    size, episode length and visibility (:func:`check_dataset_matches`).

    Args:
        spec: the :class:`~hevbook.experiments.run_specs.DatasetSpec`.
        work_dir: the work directory (the dataset goes to its ``data/``).
        progress: show the recorder's progress bar.

    Returns:
        The dataset directory.

    Raises:
        ValueError: a complete dataset there was recorded otherwise.
    """
    from ..data import record_dataset
    from ..data.format import MANIFEST_NAME, read_manifest

    path = dataset_dir(work_dir, spec)
    with file_lock(path + ".lock"):
        manifest = os.path.join(path, MANIFEST_NAME)
        if os.path.isfile(manifest) and read_manifest(path).get("complete"):
            check_dataset_matches(spec, read_manifest(path), path)
            return path
        record_dataset(spec.env, spec.episodes, path, policy="heuristic", seed=spec.seed,
                       resume=True, image_size=tuple(spec.image_size),
                       env_options=spec.record_options(), progress=progress,
                       episode_steps=spec.episode_steps, visibility=spec.visibility,
                       visibility_occlusion=spec.occlusion)
    return path


def check_dataset_matches(spec, manifest: dict, path: str) -> None:
    """Check that a recorded dataset is the one a spec describes.

    Args:
        spec: the :class:`~hevbook.experiments.run_specs.DatasetSpec`.
        manifest: the dataset's manifest.
        path: its directory (for the message).

    Raises:
        ValueError: naming each field that differs, with both values.
    """
    recorded_visibility = manifest.get("visibility") or None
    want = {"env": spec.env, "policy": "heuristic", "seed": spec.seed,
            "episodes_requested": spec.episodes, "image_size": list(spec.image_size),
            "episode_steps": spec.episode_steps,
            "visibility": bool(spec.visibility),
            "occlusion": bool(spec.occlusion)}
    got = {"env": manifest.get("env"), "policy": manifest.get("policy"),
           "seed": manifest.get("seed"), "episodes_requested": manifest.get("episodes_requested"),
           "image_size": list(manifest.get("image_size") or []),
           "episode_steps": manifest.get("episode_steps"),
           "visibility": recorded_visibility is not None,
           "occlusion": bool(recorded_visibility and recorded_visibility.get("occlusion"))}
    recorded_options = manifest.get("env_options", {})
    for key, value in spec.record_options().items():
        want[f"env_options.{key}"] = plain_json(value)
        got[f"env_options.{key}"] = recorded_options.get(key)
    differ = [f"{k}: recorded {got[k]!r}, the grid wants {want[k]!r}" for k in want
              if got[k] != want[k]]
    if differ:
        raise ValueError(f"the dataset at {path} is not the grid's {spec.name!r}: "
                         + "; ".join(differ) + " (move it away to record it again)")


def loop_models_dir(results_dir: str) -> str:
    """Where the results of the closed-loop grid's perception models go (apart from Table 2's).

    Args:
        results_dir: the results directory.
    """
    return os.path.join(results_dir, "loop-models")


def run_log_path(work_dir: str, run) -> str:
    """Where a run's output goes when a scheduler of hevbook starts it: ``WORK/logs/ID.log``,
    with the id's slashes as underscores (each start appends a header line to it).

    Args:
        work_dir: the work directory.
        run: the run.
    """
    return os.path.join(work_dir, "logs", run.id.replace("/", "_") + ".log")
