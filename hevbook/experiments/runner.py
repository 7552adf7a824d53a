"""Running a grid: one run at a time in this process, or many as child processes.

:func:`execute` runs one run of a grid to the end and writes its result; it is idempotent and
resumable: a finished run returns its stored result, an interrupted one continues from its last
checkpoint (the dataset recording, the training and the evaluation each pick up where they
stopped). :func:`run_grid` starts ``hevbook experiment KIND --run ID`` child processes, ``jobs``
at a time, one torch thread each, and sends an interruption on to them, so they checkpoint.

Where things go, and how they are written, is :mod:`hevbook.experiments.storage`.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone

from .grid import find_run, grid
from .run_specs import LoopRun, MarlRun, PerceptionRun
from .storage import (RESULT_VERSION, dataset_dir, default_results_dir, default_work_dir,
                      ensure_dataset, file_lock, loop_models_dir, plain_json, read_result,
                      result_path, run_log_path, write_json)

_STARTED_AT_COMMIT: dict = {}


def _started_commit() -> str | None:
    """The commit of the code this process imported (read once, when a run starts: editing the
    checkout while a run trains does not change what it records)."""
    if "commit" not in _STARTED_AT_COMMIT:
        from ..provenance import source_commit

        _STARTED_AT_COMMIT["commit"] = source_commit()
    return _STARTED_AT_COMMIT["commit"]


def _header(run, command: str | None) -> dict:
    return {"version": RESULT_VERSION, "id": run.id, "kind": run.kind, "profile": run.profile,
            "run": plain_json(run.to_dict()), "commit": _started_commit(), "command": command,
            "host": {"machine": platform.machine(), "cpus": os.cpu_count(),
                     "python": platform.python_version()},
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def _iou_row(metrics: dict, classes) -> dict:
    keys = ["iou@0.4", "iou@0.5"] + [f"iou@0.4/{c}" for c in classes]
    return {k: float(metrics[k]) for k in keys}


def execute_perception(run: PerceptionRun, work_dir: str, results_dir: str, threads: int = 1,
                       progress: bool = False, command: str | None = None,
                       need_model: bool = False) -> dict:
    """Record (if needed), train, evaluate and store one perception run.

    The model is compared on the same validation episodes with the two trivial baselines of
    :mod:`hevbook.perception.baselines`: all empty, and the map prior fitted on the run's own
    training split in the same frame. A run with a held-out dataset (and no report dataset) is
    evaluated on all of it too (model and prior).

    A run with a report dataset (the grounded grid) is also scored by the one rule of
    :func:`hevbook.perception.calibration.score_predictor` on it (:func:`report_scores`): the
    model, the map prior (through its soft map) and the empty map, at 0.4 and at per-class
    thresholds calibrated on its calibration half, on all cells and on the visible ones; with
    the pose head's errors there, for a model that estimates its poses; its held-out colours
    the same way. The result holds these under ``report``, beside the ``validation`` block.

    Args:
        run: the :class:`~hevbook.experiments.run_specs.PerceptionRun`.
        work_dir: the work directory.
        results_dir: the results directory.
        threads: torch threads.
        progress: show progress bars.
        command: the command line to record in the result.
        need_model: the caller loads the model from the work directory. If the result is stored
            but the work directory lost the model (another machine, a cleaned work directory),
            train it again from the same seed and evaluate it; the stored result stays as it was.

    Returns:
        The stored result; with ``need_model`` and a model trained again, the fresh evaluation
        instead, with ``retrained: True``.
    """
    import torch

    from ..data import open_dataset, split_by_episode
    from ..perception import (MapPrior, empty_probabilities, load_model, train_perception)
    from ..perception.train import METRICS_NAME, evaluate, resolve_device

    _started_commit()
    done = read_result(results_dir, run)
    out = os.path.join(work_dir, run.id)
    if done is not None and not (need_model
                                 and not os.path.isfile(os.path.join(out, METRICS_NAME))):
        return done
    data = ensure_dataset(run.dataset, work_dir, progress=progress)
    heldout = ensure_dataset(run.heldout, work_dir, progress=progress) if run.heldout else None
    report_data = (ensure_dataset(run.report, work_dir, progress=progress) if run.report
                   else None)
    config = perception_train_config(run, data, out, threads)
    with file_lock(out + ".lock"):  # closed-loop runs share one model: one trains it
        if not os.path.isfile(os.path.join(out, METRICS_NAME)):
            resume = os.path.isfile(os.path.join(out, "config.json"))
            result = train_perception(config, resume=resume, progress=progress)
            if not result["complete"]:
                raise RuntimeError(f"{run.id}: training stopped at step {result['step']}")
    with open(os.path.join(out, METRICS_NAME)) as f:
        trained = json.load(f)
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        # a grounded model's batches carry the recorded poses: the true-pose ceiling reads them,
        # the pose head is scored against them
        poses = run.grounding != "none"
        ds = open_dataset(data, target=run.target, include_poses=poses)
        classes = ds.manifest["classes"]
        train_idx, val_idx = split_by_episode(ds, config.val_fraction, seed=run.seed)
        model = load_model(out).to(resolve_device("auto"))
        prior = MapPrior.fit(ds, train_idx)
        t0 = time.perf_counter()
        validation = {"model": _iou_row(evaluate(model, ds, val_idx), classes),
                      "prior": _iou_row(evaluate(prior, ds, val_idx), classes),
                      "empty": _iou_row(evaluate(empty_probabilities, ds, val_idx), classes),
                      "samples": len(val_idx),
                      "episodes": len(set(ds.episode_of_sample[val_idx].tolist()))}
        if run.seed == 0 and done is None:  # a few qualitative predictions, small to commit
            from .examples import write_examples

            write_examples(run, model, prior, ds, val_idx, results_dir)
        held, report = None, None
        if heldout is not None and report_data is None:
            hs = open_dataset(heldout, target=run.target)
            every = list(range(len(hs)))
            held = {"dataset": run.heldout.name, "samples": len(every),
                    "model": _iou_row(evaluate(model, hs, every), classes),
                    "prior": _iou_row(evaluate(prior, hs, every), classes)}
        if report_data is not None:
            report = report_scores(model, prior, report_data, run.target, run.report.name)
            report["train_minutes"] = trained["train_seconds"] / 60
            report["heldout"] = (report_scores(model, prior, heldout, run.target,
                                               run.heldout.name)
                                 if heldout is not None else None)
        eval_seconds = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads_before)
    result = dict(_header(run, command), classes=classes, validation=validation, heldout=held,
                  train={"steps": trained["steps"], "seconds": trained["train_seconds"],
                         "threads": trained["threads"], "parameters": trained["parameters"],
                         "train_samples": len(train_idx)},
                  eval_seconds=eval_seconds)
    if report is not None:
        result["report"] = report
    if done is not None:
        return plain_json(dict(result, retrained=True))
    write_json(result_path(results_dir, run), result)
    return plain_json(result)


def perception_train_config(run: PerceptionRun, data: str, out: str, threads: int = 1):
    """The training config of a perception run: the stock
    :class:`~hevbook.perception.train.PerceptionTrainConfig` with the run's steps, batch,
    seed, backbone, grounding and geometry, and its ``settings``.

    Args:
        run: the :class:`~hevbook.experiments.run_specs.PerceptionRun`.
        data: its dataset directory.
        out: its run directory.
        threads: torch threads.

    Returns:
        The :class:`~hevbook.perception.train.PerceptionTrainConfig`.

    Raises:
        ValueError: a setting that is not a field of the config, or one of the fields the run
            itself sets.
    """
    import dataclasses

    from ..perception import HEVCVTConfig, PerceptionTrainConfig

    settings = dict(run.settings)
    names = {f.name for f in dataclasses.fields(PerceptionTrainConfig)}
    own = {"data", "target", "out", "steps", "batch_size", "seed", "threads", "model"}
    bad = sorted(k for k in settings if k not in names or k in own)
    if bad:
        raise ValueError(f"{run.id}: settings {bad} are not PerceptionTrainConfig fields a run "
                         f"may set; allowed: {sorted(names - own)}")
    model = {"backbone": run.backbone, "grounding": run.grounding}
    if run.geometry:
        model["geometry"] = tuple(run.geometry)
    return PerceptionTrainConfig(
        data=data, target=run.target, out=out, steps=run.steps, batch_size=run.batch_size,
        seed=run.seed, threads=threads, checkpoint_every=100, model=HEVCVTConfig(**model),
        **settings)


def report_scores(model, prior, path: str, target: str, name: str) -> dict:
    """A model and both baselines scored on a report dataset by the one rule
    (:func:`hevbook.perception.calibration.score_predictor`): the dataset's episodes split in
    half (:data:`~hevbook.experiments.grid.REPORT_SPLIT_SEED`), thresholds calibrated per class
    on one half, IoU at 0.4 and at them on the other, on all cells and, where the dataset has
    masks, on the visible ones.

    Args:
        model: the trained :class:`~hevbook.perception.model.HEVCVT`.
        prior: the :class:`~hevbook.perception.baselines.MapPrior` of its training split
            (scored through :meth:`~hevbook.perception.baselines.MapPrior.occupancy_probabilities`).
        path: the report dataset's directory.
        target: the frame of the map.
        name: the dataset's name (recorded in the block).

    Returns:
        ``{"dataset", "cells", "calibration_samples", "reported_samples",
        "calibration_episodes", "reported_episodes", "model", "prior", "empty", "pose"}``: each
        of ``model``, ``prior`` and ``empty`` as ``score_predictor`` gives it (per cell set:
        the calibrated ``thresholds`` per class, ``iou@0.4``, ``iou@cal`` and their per-class
        keys); ``pose`` the pose head's errors on the reported half (``metres`` and
        ``degrees`` medians, ``metres_mean``, ``within_cell``), ``None`` for a model without
        a pose head.
    """
    from ..data import open_dataset, split_by_episode
    from ..perception import empty_probabilities
    from ..perception.calibration import score_predictor
    from ..perception.train import Predictions, evaluate
    from .grid import REPORT_SPLIT_SEED, REPORTED_FRACTION

    rs = open_dataset(path, target=target, include_poses=model.config.grounding != "none")
    calibration, reported = split_by_episode(rs, REPORTED_FRACTION,
                                             seed=REPORT_SPLIT_SEED)
    cells = ("all", "visible") if rs.has_visibility else ("all",)
    block = {"dataset": name, "cells": list(cells),
             "calibration_samples": len(calibration), "reported_samples": len(reported),
             "calibration_episodes": len(set(rs.episode_of_sample[calibration].tolist())),
             "reported_episodes": len(set(rs.episode_of_sample[reported].tolist()))}
    # the model's maps and poses are computed once, for the scores and the pose error both
    predicted = Predictions(model, rs, [*calibration, *reported])
    for who, predictor in (("model", predicted), ("prior", prior.occupancy_probabilities),
                           ("empty", empty_probabilities)):
        block[who] = score_predictor(predictor, rs, calibration, reported, cells=cells)
    block["pose"] = None
    if model.config.grounding == "estimated":
        errors = evaluate(predicted, rs, reported)
        block["pose"] = {k.split("/", 1)[1]: v for k, v in errors.items()
                         if k.startswith("pose/")}
    return block


def write_missing_examples(profile: str, work_dir: str, results_dir: str,
                           only: str | None = None, threads: int = 1) -> list[str]:
    """Write the qualitative examples (:mod:`~hevbook.experiments.examples`) of every finished
    seed-0 perception run that has none yet and whose model is still in the work directory.

    Args:
        profile: the grid's profile.
        work_dir: the work directory (models, datasets).
        results_dir: the results directory.
        only: a glob on run ids, or ``None``.
        threads: torch threads.

    Returns:
        The files written.
    """
    import torch

    from ..data import open_dataset, split_by_episode
    from ..perception import MapPrior, load_model
    from ..perception.train import METRICS_NAME, PerceptionTrainConfig
    from .examples import examples_path, write_examples
    from .grid import grid

    written = []
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for run in grid("perception", profile, only):
            out = os.path.join(work_dir, run.id)
            if (run.seed != 0 or read_result(results_dir, run) is None
                    or os.path.isfile(examples_path(results_dir, run))
                    or not os.path.isfile(os.path.join(out, METRICS_NAME))):
                continue
            ds = open_dataset(dataset_dir(work_dir, run.dataset), target=run.target,
                              include_poses=run.grounding != "none")  # the true-pose ceiling's
            # the split execute_perception used: the config's default validation share
            train_idx, val_idx = split_by_episode(ds, PerceptionTrainConfig.val_fraction,
                                                  seed=run.seed)
            written.append(write_examples(run, load_model(out), MapPrior.fit(ds, train_idx), ds,
                                          val_idx, results_dir))
    finally:
        torch.set_num_threads(threads_before)
    return written


def _curve(log: dict, points: int = 100) -> dict:
    """A learning curve thinned to about ``points`` rows, for the results file (with each
    row's curriculum ``stage`` where the run has one)."""
    import numpy as np

    keys = [k for k in ("agent_steps", "stage", "success", "length", "return", "delivered")
            if k in log]
    n = len(log["agent_steps"]) if "agent_steps" in log else 0
    if n == 0:
        return {k: [] for k in keys}
    idx = np.unique(np.linspace(0, n - 1, min(points, n)).round().astype(int))
    return {k: [None if not np.isfinite(v) else round(float(v), 4) for v in log[k][idx]]
            for k in keys}


def execute_marl(run: MarlRun, work_dir: str, results_dir: str, threads: int = 1,
                 progress: bool = False, command: str | None = None,
                 need_team: bool = False) -> dict:
    """Train (resuming), evaluate and store one MARL run: MA-POCA on the run's preset, then
    ``eval_episodes`` episodes from the evaluation seed, sampling actions.

    Args:
        run: the :class:`~hevbook.experiments.run_specs.MarlRun`.
        work_dir: the work directory.
        results_dir: the results directory.
        threads: torch threads.
        progress: show a progress bar.
        command: the command line to record in the result.
        need_team: the caller loads the team from the work directory. If the result is stored
            but the work directory lost the team, train it again from the same seed and
            evaluate it; the stored result stays as it was.

    Returns:
        The stored result; with ``need_team`` and a team trained again, the fresh evaluation
        instead, with ``retrained: True``.
    """
    from ..marl.convergence import ConvergenceRule
    from ..marl.poca import CHECKPOINT, POCAConfig, train_poca

    _started_commit()
    out = os.path.join(work_dir, run.id)

    def stored():
        done = read_result(results_dir, run)
        if done is None or (need_team and not _team_complete(out, run.steps)):
            return None
        return done

    done = stored()
    if done is not None:
        return done
    config = POCAConfig(env=run.env, frame=run.frame, preset=run.preset,
                        env_options=run.env_options(), seed=run.seed, threads=threads,
                        **dict(run.settings))
    with file_lock(out + ".lock"):  # a closed-loop run may ask for the same team
        done = stored()
        if done is not None:
            return done
        resume = os.path.isfile(os.path.join(out, CHECKPOINT))
        if not resume and os.path.isdir(out) and os.listdir(out):
            import shutil  # a run that stopped before its first checkpoint: start it again

            shutil.rmtree(out)
        rule = ConvergenceRule() if run.cap is not None else None
        # the grid's rule judges every run of the grid: one saved under an earlier rule adopts
        # it (train_poca says so) and trains on if the new rule does not hold yet
        row = train_poca(config, run.steps, out, resume=resume, progress=progress,
                         checkpoint_every=10, convergence=rule, max_agent_steps=run.cap,
                         replace_rule=True)
        if row.get("agent_steps", 0) < run.steps:
            raise RuntimeError(f"{run.id}: training stopped at {row.get('agent_steps')} "
                               f"agent steps")
        return _evaluate_marl(run, out, row, results_dir, threads, command,
                              write=read_result(results_dir, run) is None)


def _team_complete(out: str, steps: int) -> bool:
    """Whether the work directory ``out`` holds a team trained for ``steps`` agent steps."""
    from ..marl.plots import read_log
    from ..marl.poca import CHECKPOINT

    if not all(os.path.isfile(os.path.join(out, name)) for name in (CHECKPOINT, "log.csv")):
        return False
    log = read_log(out)
    done = log.get("agent_steps", ())
    return len(done) > 0 and int(done[-1]) >= steps


#: the training success rates whose first crossing a trained-until-flat run records (the
#: learning speed, reported apart from the trained team's figures)
SPEED_THRESHOLDS = (0.5, 0.8)


def _log_rows(log: dict, stages: int) -> list[dict]:
    """A run's log columns as rows of ``agent_steps``, ``success`` and ``stage_episodes`` (the
    episodes finished in the row's stage so far), those of the last of its ``stages``
    curriculum stages (:func:`~hevbook.marl.poca.train.final_stage_rows`)."""
    from ..marl.poca import final_stage_rows

    steps = log.get("agent_steps", ())
    stage = log["stage"] if "stage" in log else [0] * len(steps)
    episodes = log["episodes"] if "episodes" in log else [0] * len(steps)
    rows, before, last = [], 0, (None, 0)
    for a, s, k, e in zip(steps, log.get("success", ()), stage, episodes):
        if last[0] is not None and int(k) != last[0]:
            before = last[1]  # the episodes of the stages before this one
        rows.append({"agent_steps": float(a), "success": float(s), "stage": int(k),
                     "stage_episodes": int(e) - before})
        last = (int(k), int(e))
    return final_stage_rows(rows, stages)


def _evaluate_marl(run, out, row, results_dir, threads, command, write=True):
    import hevbook

    from ..marl.convergence import ConvergenceRule, steps_to_success
    from ..marl.evaluate import EVAL_SEED, evaluate_policy_factory, load_team
    from ..marl.poca import POCAConfig
    from ..marl.plots import read_log

    make, spec = load_team(out)
    env = hevbook.make_env(run.env, frame=run.frame, preset=run.preset, **run.env_options())
    t0 = time.perf_counter()
    evaluation = evaluate_policy_factory(env, make, run.eval_episodes, EVAL_SEED)
    eval_seconds = time.perf_counter() - t0
    log = read_log(out)
    train_seconds = float(log["wall_s"][-1]) if "wall_s" in log else None
    episodes = {k: [v.item() if hasattr(v, "item") else v for v in vals]
                for k, vals in evaluation["episodes"].items()}
    train = {"agent_steps": int(row["agent_steps"]), "seconds": train_seconds,
             "threads": threads, "curve": _curve(log)}
    if run.cap is not None:  # trained until flat: whether it got there, and how fast it learnt
        rows = _log_rows(log, len(dict(run.settings).get("curriculum", ())) or 1)
        rule = ConvergenceRule()
        train["rule"] = json.loads(rule.to_json())
        train["convergence"] = plain_json(rule.check(rows))
        train["capped"] = not train["convergence"]["converged"]
        window = dict(run.settings).get("promote_window", POCAConfig.promote_window)
        train["steps_to_success"] = {f"{t:g}": steps_to_success(rows, t, min_episodes=window)
                                     for t in SPEED_THRESHOLDS}
    result = dict(_header(run, command), limit=env.max_steps, summary=evaluation["summary"],
                  episodes=episodes, eval_seed=EVAL_SEED, train=train,
                  eval_seconds=eval_seconds)
    if not write:
        return plain_json(dict(result, retrained=True))
    write_json(result_path(results_dir, run), result)
    return plain_json(result)


def execute_loop(run: LoopRun, work_dir: str, results_dir: str, threads: int = 1,
                 progress: bool = False, command: str | None = None) -> dict:
    """Train what a closed-loop run needs (its team, its model; each only once, and again only
    where the work directory lost it: the result then says ``retrained`` and records the time
    in ``retrain_seconds``), then play the same evaluation episodes with ground-truth grids,
    with HEV-CVT's predicted map and with the predicted channels left empty
    (:func:`hevbook.perception.closed_loop.evaluate_closed_loop`).

    The model sees camera images only, a grounded one too (it estimates its poses). A run
    whose model has a report dataset (the grounded loop) also records, under ``model``, its
    ``grounding`` and its ``report``: the scores of :func:`report_scores` on a report set of
    the team's preset and the pose head's errors there, so the team on predicted maps can be
    read beside what those maps scored.

    Args:
        run: the :class:`~hevbook.experiments.run_specs.LoopRun`.
        work_dir: the work directory (the team's and the model's runs live there).
        results_dir: the results directory.
        threads: torch threads.
        progress: show progress bars.
        command: the command line to record in the result.

    Returns:
        The stored result.
    """
    import hevbook
    import torch

    from ..data import open_dataset
    from ..marl.evaluate import EVAL_SEED, load_team
    from ..perception import load_model
    from ..perception.closed_loop import evaluate_closed_loop
    from ..perception.train import resolve_device

    _started_commit()
    done = read_result(results_dir, run)
    if done is not None:
        return done
    team_result = execute_marl(run.team, work_dir, results_dir, threads=threads,
                               progress=progress, need_team=True)
    model_result = execute_perception(run.perception, work_dir, loop_models_dir(results_dir),
                                      threads=threads, progress=progress, need_model=True)
    # what was trained again because the work directory had lost it (its stored result stands)
    retrained = {name: r["train"]["seconds"] or 0.0
                 for name, r in (("team", team_result), ("model", model_result))
                 if r.get("retrained")}
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        make, _ = load_team(os.path.join(work_dir, run.team.id))
        model = load_model(os.path.join(work_dir, run.perception.id)).to(
            resolve_device("auto"))
        data = dataset_dir(work_dir, run.perception.dataset)
        classes = open_dataset(data).manifest["classes"]
        env = hevbook.make_env(run.team.env, frame="world", preset=run.team.preset,
                               **run.team.env_options())
        t0 = time.perf_counter()
        played = evaluate_closed_loop(env, make, model, classes, run.perception.dataset.image_size,
                                      run.episodes, EVAL_SEED, progress=progress)
        eval_seconds = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads_before)
    result = dict(_header(run, command), limit=env.max_steps, eval_seed=EVAL_SEED,
                  variants={v: {"summary": r["summary"], "episodes": r["episodes"],
                                **({"map_iou": r["map_iou"]} if "map_iou" in r else {})}
                            for v, r in played.items()},
                  model={"id": run.perception.id, "validation": model_result["validation"],
                         "retrained": "model" in retrained,
                         # a grounded model's report scores and pose errors (report_scores)
                         **({"grounding": run.perception.grounding,
                             "report": model_result["report"]}
                            if "report" in model_result else {})},
                  team={"id": run.team.id, "summary": team_result["summary"],
                        "retrained": "team" in retrained},
                  eval_seconds=eval_seconds, retrain_seconds=sum(retrained.values()))
    write_json(result_path(results_dir, run), result)
    return plain_json(result)


def execute(kind: str, profile: str, run_id: str, work_dir: str | None = None,
            results_dir: str | None = None, threads: int = 1, progress: bool = False,
            command: str | None = None) -> dict:
    """Run one run of a grid to the end (see the module docstring) and return its result.

    Args:
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.
        profile: the grid's profile.
        run_id: the run's id.
        work_dir: the work directory (default :func:`~hevbook.experiments.storage.default_work_dir`).
        results_dir: the results directory (default :func:`~hevbook.experiments.storage.default_results_dir`).
        threads: torch threads.
        progress: show progress bars.
        command: the command line to record in the result.

    Returns:
        The stored result.

    Raises:
        ValueError: no such run.
    """
    run = find_run(kind, profile, run_id)
    work_dir = work_dir or default_work_dir(profile)
    results_dir = results_dir or default_results_dir(profile)
    fn = {"perception": execute_perception, "marl": execute_marl, "loop": execute_loop}[kind]
    return fn(run, work_dir, results_dir, threads=threads, progress=progress, command=command)


def run_command(run, work_dir: str | None = None, results_dir: str | None = None,
                threads: int = 1) -> list[str]:
    """The command line that runs one run (what ``--list`` prints).

    Args:
        run: the run.
        work_dir: a work directory to pass on, or ``None`` for the default.
        results_dir: a results directory to pass on, or ``None`` for the default.
        threads: torch threads of the run.

    Returns:
        The arguments, ``hevbook`` first.
    """
    cmd = ["hevbook", "experiment", run.kind, "--profile", run.profile, "--run", run.id]
    if work_dir:
        cmd += ["--work", work_dir]
    if results_dir:
        cmd += ["--results", results_dir]
    if threads != 1:
        cmd += ["--threads", str(threads)]
    return cmd


def unfinished_runs(kind: str, profile: str, results_dir: str,
                    only: str | None = None) -> tuple[list, list[str]]:
    """The runs of a grid a scheduler still has to start, and the ids of those already done.

    Args:
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.
        profile: the grid's profile.
        results_dir: the results directory (a run with a result there for its config is done).
        only: a glob on run ids, or ``None`` for all.

    Returns:
        ``(pending runs in grid order, ids of the finished runs)``.
    """
    pending, done = [], []
    for run in grid(kind, profile, only):
        if read_result(results_dir, run) is None:
            pending.append(run)
        else:
            done.append(run.id)
    return pending, done


def run_grid(kind: str, profile: str, jobs: int = 1, only: str | None = None,
             work_dir: str | None = None, results_dir: str | None = None,
             threads: int = 1, progress: bool = True) -> dict:
    """Run every unfinished run of a grid, ``jobs`` child processes at a time.

    Each child is ``python -m hevbook experiment KIND --run ID`` with its output in the work
    directory's ``logs/``. An interruption (Ctrl-C, SIGTERM) is passed on to the children, which
    checkpoint; running the same command again resumes.

    Args:
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.
        profile: the grid's profile.
        jobs: runs at once.
        only: a glob on run ids, or ``None`` for all.
        work_dir: the work directory (default :func:`~hevbook.experiments.storage.default_work_dir`).
        results_dir: the results directory (default :func:`~hevbook.experiments.storage.default_results_dir`).
        threads: torch threads per run.
        progress: a progress bar over the runs.

    Returns:
        ``{"finished": [ids], "failed": {id: log file}, "skipped": [ids already done]}``.

    Raises:
        ValueError: ``jobs`` is not a positive integer.
    """
    from tqdm import tqdm

    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    work_dir = work_dir or default_work_dir(profile)
    results_dir = results_dir or default_results_dir(profile)
    pending, skipped = unfinished_runs(kind, profile, results_dir, only)
    finished, failed, active = [], {}, {}
    bar = tqdm(total=len(pending) + len(skipped), initial=len(skipped),
               desc=f"{kind} grid ({profile})", unit="run", disable=not progress,
               dynamic_ncols=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))

    def start(run):
        log_path = run_log_path(work_dir, run)
        os.makedirs(os.path.dirname(log_path), exist_ok=True)
        cmd = [sys.executable, "-m", "hevbook"] + run_command(
            run, work_dir, results_dir, threads)[1:] + ["--no-progress"]
        log = open(log_path, "a")
        log.write(f"# {' '.join(cmd)}  ({datetime.now(timezone.utc).isoformat()})\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        active[proc] = (run, log, log_path)

    def terminate(signum=None, frame=None):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        while pending or active:
            while pending and len(active) < jobs:
                start(pending.pop(0))
            time.sleep(0.5)
            for proc in [p for p in active if p.poll() is not None]:
                run, log, log_path = active.pop(proc)
                log.close()
                if proc.returncode == 0 and read_result(results_dir, run) is not None:
                    finished.append(run.id)
                else:
                    failed[run.id] = log_path
                    bar.write(f"{run.id} failed (exit {proc.returncode}); see {log_path}")
                bar.update(1)
    except KeyboardInterrupt:
        for proc in active:
            proc.send_signal(signal.SIGTERM)
        for proc, (run, log, _) in active.items():
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
            log.close()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        bar.close()
    return {"finished": finished, "failed": failed, "skipped": skipped}
