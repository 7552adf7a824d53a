"""Summaries of finished runs: the paper's Table 2 (IoU) and Table 3 (episode length), with
intervals across seeds, the baselines, and one verdict per claim.

Summaries read whatever results are in a results directory, from any machine, and never run
anything. A cell's figure is the interquartile mean over its seeds with a 95 % stratified-
bootstrap interval, and a comparison is decided only by intervals that do not overlap: the rule
of :mod:`hevbook.experiments.verdicts`, whose ``VERDICTS`` are the three a comparison can reach.

The paper's own figures are :data:`PAPER_TABLE2` and :data:`PAPER_TABLE3`.

Table 2 again (:func:`report_table`, the grounded grid) reads the runs that were scored on a report
dataset by the one rule of :func:`hevbook.perception.calibration.score_predictor`: per dataset,
frame and class, the grounded model beside the paper's variant and the true-pose ceiling, the
map prior and the empty map, at 0.4 and at calibrated thresholds, on all cells and on visible
cells, with the same intervals and verdicts. :func:`perception_table` keeps the first Table 2
to the runs without a report and adds Table 2 again under ``"report"``.
"""

from __future__ import annotations

import json
import os

import numpy as np

from ..marl.convergence import ConvergenceRule, window_change
from ..marl.evaluate import PAPER_UNIT
from . import verdicts
from .findings import LEARNED_SUCCESS, no_team_learned
from .grid import GROUNDED_LEFT_OUT
from .run_specs import FRAMES, marl_column_name, marl_row_name
from .verdicts import compare, explain, interval, overall, p_improvement

#: Table 2 of the paper: HEV-CVT validation IoU (%), one model per cell.
PAPER_TABLE2 = {"push_block": {"world": 96.94, "ego": 63.87, "ego_forward": 64.22},
                "dungeon_escape": {"world": 43.53, "ego": 13.47, "ego_forward": 26.07},
                "planar_construction": {"world": 48.37, "ego": 35.45, "ego_forward": 10.16}}
#: Table 3 of the paper: MA-POCA episode length, mean +- sd over successful episodes.
PAPER_TABLE3 = {"push_block": {"world": (100.1, 40.6), "ego": (137.9, 53.5),
                               "ego_forward": (124.9, 47.4)},
                "dungeon_escape": {"world": (15.1, 0.81), "ego": (17.3, 0.87),
                                   "ego_forward": (18.4, 1.44)},
                "planar_construction": {"world": (176.9, 40.8), "ego": (233.8, 73.7),
                                        "ego_forward": (239.8, 75.8)}}
#: classes that stand still in every scene of an env (the map prior gets them right).
STATIC_CLASSES = {"goal"}

def load_results(results_dir: str, kind: str) -> list[dict]:
    """Every stored result of one kind under a results directory, in id order.

    Args:
        results_dir: the results directory.
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.

    Returns:
        The result dicts.

    Raises:
        ValueError: an unknown kind.
    """
    if kind not in ("perception", "marl", "loop"):
        raise ValueError(f"unknown experiment {kind!r}; allowed: ['perception', 'marl', 'loop']")
    root = os.path.join(results_dir, kind)
    out = []
    for dirpath, _, files in os.walk(root):
        for name in sorted(files):
            if name.endswith(".json"):
                with open(os.path.join(dirpath, name)) as f:
                    out.append(json.load(f))
    return sorted(out, key=lambda r: r["id"])


def perception_table(results: list[dict]) -> dict:
    """Table 2 from perception results: per dataset (row) and target frame (column), the pooled
    IoU at 0.4 and each class's, for HEV-CVT, the map prior and the empty map; held-out
    colours where a run has them; verdicts on the claim and on the moving classes.

    Only the runs without a report dataset make this table (the first grid); those with one
    make Table 2 again (:func:`report_table`), which comes with it under ``"report"``.

    Args:
        results: perception results (:func:`load_results`).

    Returns:
        ``{"rows": {dataset: {"env", "classes", "cells": {frame: ...}, "verdict", ...}},
        "claim": verdict, "moving_classes": verdict, "runs": n, "report": Table 2 again}``.
    """
    reported = [r for r in results if r.get("report")]
    results = [r for r in results if not r.get("report")]
    rows: dict[str, dict] = {}
    for r in results:
        name, frame = r["run"]["dataset"]["name"], r["run"]["target"]
        row = rows.setdefault(name, {"env": r["run"]["dataset"]["env"], "classes": r["classes"],
                                     "options": r["run"]["dataset"]["options"], "_runs": {}})
        row["_runs"].setdefault(frame, []).append(r)
    for name, row in rows.items():
        cells = {}
        for frame in FRAMES:
            runs = row["_runs"].get(frame, [])
            if not runs:
                continue
            cell = {"seeds": sorted(r["run"]["seed"] for r in runs),
                    "train_minutes": float(np.mean([r["train"]["seconds"] for r in runs]) / 60)}
            for who in ("model", "prior", "empty"):
                cell[who] = {key: interval([r["validation"][who][key] for r in runs])
                             for key in ["iou@0.4", "iou@0.5"]
                             + [f"iou@0.4/{c}" for c in row["classes"]]}
            if all(r.get("heldout") for r in runs):
                cell["heldout"] = {who: {key: interval([r["heldout"][who][key] for r in runs])
                                         for key in ["iou@0.4"]
                                         + [f"iou@0.4/{c}" for c in row["classes"]]}
                                   for who in ("model", "prior")}
            cells[frame] = cell
        del row["_runs"]
        row["cells"] = cells
        model = {f: c["model"]["iou@0.4"] for f, c in cells.items()}
        others = [model.get(f) for f in FRAMES if f != "world"]
        row["verdict"] = compare(model.get("world"), others, higher_is_better=True)
        row["why"] = explain(model.get("world"), {f: model.get(f) for f in FRAMES if f != "world"},
                             True)
        row["p_world_better"] = {f: p_improvement(model.get("world"), model.get(f), True)
                                 for f in FRAMES if f != "world"}
        moving = [c for c in row["classes"] if c not in STATIC_CLASSES]
        world = cells.get("world")
        row["moving"] = {}
        for c in moving:
            key = f"iou@0.4/{c}"
            beats_prior = (compare(world["model"][key], [world["prior"][key]], True)
                           if world else "inconclusive")
            vs_frames = compare(world["model"][key] if world else None,
                                [cells[f]["model"][key] if f in cells else None
                                 for f in FRAMES if f != "world"], True)
            row["moving"][c] = {
                "world_beats_prior": beats_prior, "world_beats_ego": vs_frames,
                "why_prior": explain(world["model"][key] if world else None,
                                     {"the map prior": world["prior"][key] if world else None},
                                     True),
                "why_ego": explain(world["model"][key] if world else None,
                                   {f: cells[f]["model"][key] if f in cells else None
                                    for f in FRAMES if f != "world"}, True)}
        paper = PAPER_TABLE2.get(row["env"])
        row["paper"] = paper
    return {"rows": rows, "claim": overall([r["verdict"] for r in rows.values()]),
            "moving_classes": overall([m["world_beats_ego"] for r in rows.values()
                                        for m in r["moving"].values()]),
            "runs": len(results), "report": report_table(reported)}


#: the models of a row of Table 2 again, as a run's ``variant`` names them
#: (:class:`~hevbook.experiments.run_specs.PerceptionRun`), in the order the table shows them.
VARIANTS = ("grounded", "paper", "true-pose")
_VARIANT_OF_GROUNDING = {"estimated": "grounded", "none": "paper", "true": "true-pose"}
#: what the markdown calls each variant and baseline.
_PREDICTOR_NAMES = {"grounded": "HEV-CVT grounded", "paper": "HEV-CVT, paper's variant",
                    "true-pose": "HEV-CVT, true pose", "prior": "map prior",
                    "empty": "empty map"}
#: the thresholds of Table 2 again: CVT's 0.4 and the calibrated per-class ones.
REPORT_THRESHOLDS = ("0.4", "cal")
#: the rule of Table 2 again's headline verdict: all cells, at 0.4 (the paper's).
HEADLINE_RULE = "all@0.4"


def _scores(block: dict, keys) -> dict:
    """One run's report (or held-out) block as ``{cells: {who: {key: value}}}``."""
    return {cells: {who: {k: block[who][cells].get(k) for k in keys}
                    for who in ("model", "prior", "empty")}
            for cells in block["cells"]}


def _report_cell(runs: list[dict], keys, part: str = "report") -> dict:
    """The intervals across seeds of one frame and variant (``part``: the report or the
    held-out colours)."""
    blocks = [r["report"] if part == "report" else r["report"]["heldout"] for r in runs]
    cells = [c for c in blocks[0]["cells"] if all(c in b["cells"] for b in blocks)]
    per_run = [_scores(b, keys) for b in blocks]
    cell = {"seeds": sorted(r["run"]["seed"] for r in runs), "dataset": blocks[0]["dataset"],
            "scores": {c: {who: {k: interval([p[c][who][k] for p in per_run]) for k in keys}
                           for who in ("model", "prior", "empty")} for c in cells},
            "thresholds": {c: {who: [b[who][c]["thresholds"] for b in blocks]
                               for who in ("model", "prior")} for c in cells},
            "pose": None}
    if all(b.get("pose") for b in blocks):
        cell["pose"] = {k: interval([b["pose"][k] for b in blocks])
                        for k in ("metres", "degrees", "metres_mean", "within_cell")}
    return cell


def report_table(results: list[dict]) -> dict:
    """Table 2 again, from the perception runs scored on a report dataset (the grounded grid):
    per dataset (row), frame and variant (:data:`VARIANTS`), the model, the map prior and the
    empty map at 0.4 and at calibrated thresholds (:data:`REPORT_THRESHOLDS`), on all cells and
    on visible cells, pooled and per class, as intervals across seeds; the pose head's errors;
    held-out colours where a run has them; and, for the grounded model, the verdicts of each
    rule (``"all@0.4"``, ``"all@cal"``, ``"visible@0.4"``, ``"visible@cal"``): world-centric
    against both ego frames (pooled and per moving class) and world-centric against the map
    prior per moving class, decided as :func:`~hevbook.experiments.verdicts.compare` decides.

    Args:
        results: perception results (:func:`load_results`); those without a ``report`` are
            left out.

    Returns:
        ``{"rows": {dataset: {"env", "classes", "options", "frames": {frame: {variant:
        {"seeds", "train_minutes", "scores": {cells: {who: {key: interval}}}, "thresholds",
        "pose", "heldout"}}}, "compares_frames", "left_out", "verdicts": {rule: {"verdict",
        "why", "moving": {class: ...}}}}}, "claim": verdict, "moving_classes": verdict,
        "beats_prior": verdict, "runs": n, "headline_rule": rule}``; the claims are those of
        :data:`HEADLINE_RULE`, which ``headline_rule`` names. A row
        with no grounded ego-frame run (``compares_frames`` false) counts towards ``beats_prior``
        only. ``left_out`` lists the ego frames that the results' profile leaves out of the grid
        (:data:`~hevbook.experiments.grid.GROUNDED_LEFT_OUT`): the verdicts weigh the world frame
        against the ego frames the grid holds, rather than wait for runs it will never make.
    """
    results = [r for r in results if r.get("report")]
    left_out = {cell for r in results for cell in GROUNDED_LEFT_OUT.get(r.get("profile"), ())}
    rows: dict[str, dict] = {}
    for r in results:
        run = r["run"]
        variant = _VARIANT_OF_GROUNDING[run.get("grounding", "none")]
        row = rows.setdefault(run["dataset"]["name"], {
            "env": run["dataset"]["env"], "classes": r["classes"],
            "options": run["dataset"]["options"], "_runs": {}})
        row["_runs"].setdefault((run["target"], variant), []).append(r)
    for name, row in rows.items():
        keys = [f"iou@{t}{suffix}" for t in REPORT_THRESHOLDS
                for suffix in [""] + [f"/{c}" for c in row["classes"]]]
        frames: dict[str, dict] = {}
        for frame in FRAMES:
            for variant in VARIANTS:
                runs = row["_runs"].get((frame, variant))
                if not runs:
                    continue
                cell = _report_cell(runs, keys)
                cell["train_minutes"] = float(np.mean([r["report"]["train_minutes"]
                                                       for r in runs]))
                cell["heldout"] = (_report_cell(runs, keys, "heldout")
                                   if all(r["report"].get("heldout") for r in runs) else None)
                frames.setdefault(frame, {})[variant] = cell
        del row["_runs"]
        row["frames"] = frames
        # a row with no grounded ego-frame run (the book grid's rotated Push Block row) weighs
        # the world frame against the map prior only: it is no comparison of frames
        row["compares_frames"] = any("grounded" in frames.get(f, {})
                                     for f in FRAMES if f != "world")
        row["left_out"] = [f for f in FRAMES if (name, f) in left_out and f not in frames]
        row["verdicts"] = _report_verdicts(frames, row["classes"], row["left_out"])
    headline = [(r["verdicts"].get(HEADLINE_RULE), r["compares_frames"]) for r in rows.values()]
    headline = [(v, frames) for v, frames in headline if v is not None]
    return {"rows": rows, "claim": overall([v["verdict"] for v, frames in headline if frames]),
            "moving_classes": overall([m["world_beats_ego"] for v, frames in headline if frames
                                       for m in v["moving"].values()]),
            "beats_prior": overall([m["world_beats_prior"] for v, _ in headline
                                     for m in v["moving"].values()]),
            "runs": len(results), "headline_rule": HEADLINE_RULE}


def _report_verdicts(frames: dict, classes, left_out=()) -> dict:
    """The grounded model's verdicts of every rule of a row of :func:`report_table`, against
    the ego frames not in ``left_out``."""
    def grounded(frame, cells, who, key):
        cell = frames.get(frame, {}).get("grounded")
        if cell is None or cells not in cell["scores"]:
            return None
        return cell["scores"][cells][who][key]

    rules = sorted({c for f in frames.values() for v in f.values() for c in v["scores"]},
                   key=["all", "visible"].index)
    ego = [f for f in FRAMES if f != "world" and f not in left_out]
    out = {}
    for cells in rules:
        for t in REPORT_THRESHOLDS:
            key = f"iou@{t}"
            world = grounded("world", cells, "model", key)
            others = {f: grounded(f, cells, "model", key) for f in ego}
            moving = {}
            for c in [c for c in classes if c not in STATIC_CLASSES]:
                k = f"{key}/{c}"
                w = grounded("world", cells, "model", k)
                prior = grounded("world", cells, "prior", k)
                frames_c = {f: grounded(f, cells, "model", k) for f in ego}
                moving[c] = {"world_beats_prior": compare(w, [prior], True),
                             "why_prior": explain(w, {"the map prior": prior}, True),
                             "world_beats_ego": compare(w, list(frames_c.values()), True),
                             "why_ego": explain(w, frames_c, True)}
            out[f"{cells}@{t}"] = {"verdict": compare(world, list(others.values()), True),
                                   "why": explain(world, others, True),
                                   "p_world_better": {f: p_improvement(world, o, True)
                                                      for f, o in others.items()},
                                   "moving": moving}
    return out


def _rule_name(rule: str) -> str:
    cells, t = rule.split("@")
    return f"{cells} cells, " + ("at 0.4" if t == "0.4" else "calibrated")


def report_markdown(table: dict) -> str:
    """Table 2 again as Markdown: IoU (%) per dataset, frame, class and predictor under each
    rule, the pose head's errors, held-out colours, and the verdicts.

    Args:
        table: from :func:`report_table`.
    """
    rules = [f"{c}@{t}" for c in ("all", "visible") for t in REPORT_THRESHOLDS]
    head = ("| dataset | frame | class | predictor | " + " | ".join(map(_rule_name, rules))
            + " |")
    lines = ["Table 2 again: IoU (%) on the reported half of each report dataset, thresholds "
             "calibrated per class on its other half (IQM [95 % interval] (seeds))", "",
             head, "|---" * (4 + len(rules)) + "|"]

    def rows_of(part):
        out = []
        for name, row in table["rows"].items():
            for frame, variants in row["frames"].items():
                cells = {v: (c if part == "report" else c["heldout"])
                         for v, c in variants.items()}
                cells = {v: c for v, c in cells.items() if c is not None}
                if not cells:
                    continue
                baseline = next(iter(cells.values()))  # the prior of the first variant's runs
                label = name if part == "report" else f"{name} (held-out colours)"
                for c in ["pooled"] + row["classes"]:
                    suffix = "" if c == "pooled" else f"/{c}"
                    shown = [(v, cell, "model") for v, cell in cells.items()] + [
                        (who, baseline, who) for who in ("prior", "empty")]
                    for predictor, cell, who in shown:
                        values = [_fmt(cell["scores"].get(rule.split("@")[0], {}).get(who, {})
                                       .get(f"iou@{rule.split('@')[1]}{suffix}"), 100)
                                  for rule in rules]
                        out.append(f"| {label} | {frame} | {c} | {_PREDICTOR_NAMES[predictor]} | "
                                   + " | ".join(values) + " |")
        return out

    lines += rows_of("report")
    held = rows_of("heldout")
    if held:
        lines += ["", "Held-out colours, by the same rule", "", head,
                  "|---" * (4 + len(rules)) + "|"] + held
    lines += ["", "Pose head (the grounded model; reported half; medians over the live agents "
              "per run, then IQM across seeds)", "",
              "| dataset | frame | variant | position error, m | heading error, degrees | "
              "share within one map cell | training minutes |", "|---" * 7 + "|"]
    for name, row in table["rows"].items():
        for frame, variants in row["frames"].items():
            for variant, cell in variants.items():
                pose = cell["pose"] or {}
                lines.append(f"| {name} | {frame} | {variant} | {_fmt(pose.get('metres'), 1, 2)}"
                             f" | {_fmt(pose.get('degrees'))} | "
                             f"{_fmt(pose.get('within_cell'), 1, 2)} | "
                             f"{cell['train_minutes']:.1f} |")
    lines += ["", f"Claim (grounded world-centric beats both ego frames, pooled, "
              f"{_rule_name(HEADLINE_RULE)}): **{table['claim']}**; on the moving classes: "
              f"**{table['moving_classes']}**; world-centric beats the map prior on the moving "
              f"classes: **{table['beats_prior']}**.", ""]
    for name, row in table["rows"].items():
        frames = row["compares_frames"]
        left = (f"{', '.join(row['left_out'])} left out of the grid; "
                if frames and row["left_out"] else "")
        for rule, v in row["verdicts"].items():
            lines.append(f"* {name}, {_rule_name(rule)}: " + left + (
                f"pooled **{v['verdict']}** ({v['why']}); " if frames
                else "world frame only, so no comparison of frames; ") + "; ".join(
                    f"{c}: world beats the map prior **{m['world_beats_prior']}** "
                    f"({m['why_prior']})" + (f", beats the ego frames **{m['world_beats_ego']}**"
                                             f" ({m['why_ego']})" if frames else "")
                    for c, m in v["moving"].items()))
    return "\n".join(lines) + "\n"


def marl_table(results: list[dict]) -> dict:
    """Table 3 from MARL results: per env (and arena) and frame, success rate, episode length
    (timeouts at the limit) and objects delivered an episode across seeds, the paper-style
    mean +- sd over the successful episodes of all seeds, the probability that world-centric
    teams finish sooner, verdicts; the fair table's rows (runs with a ``row``,
    :func:`~hevbook.experiments.grid.fair_marl_grid`) apart, under ``"fair"``, with their
    ablation columns, convergence and learning speed. A row whose teams learned the task in no
    frame (:func:`~hevbook.experiments.findings.no_team_learned`) reads ``"inconclusive"``,
    whatever the intervals of its timeouts say.

    Args:
        results: MARL results (:func:`load_results`).

    Returns:
        ``{"rows": {cell: {"env", "preset", "cells": {frame: ...}, "verdict", ...}},
        "claim": verdict, "runs": n, "fair": {"rows": {...}, "claim": verdict over the
        primary rows (the arena fixed), "converged_claim": the same over their converged
        teams alone, "robustness": verdict over the rotated rows, "robustness_from":
        ``"fair"``, or ``"first grid"`` where the fair results have no rotated row and the
        first grid's rotated rows (trained for a fixed budget) give it}}``. A fair row also gives
        ``converged_verdict``, its verdict over the converged teams alone, and its cells
        (``frame`` or ``frame-ablation``) also give ``capped`` (the seeds whose run
        reached its cap before its training success went flat), ``agent_steps`` and
        ``steps_to_success`` (per threshold: the seeds that reached it and an interval of their
        agent steps), and ``capped_end``: where the capped runs ended, ``success`` (the
        training success over the rule's window) and ``change`` (its fitted line's change
        across the window), an interval each; empty without a capped run; and
        ``converged_length``, the episode length over the converged runs alone (``None``
        without one); ``length_change``: how much each run's training episode length still
        changed across its rule's window (:func:`~hevbook.marl.convergence.window_change`
        on the result's curve, in decisions), an interval over the runs.
    """
    first = [r for r in results if r["run"].get("row") is None]
    fair = [r for r in results if r["run"].get("row") is not None]
    rows = _marl_rows(first)
    fair_rows = _marl_rows(fair)
    claim = [r["verdict"] for r in rows.values() if r["verdict"] is not None]
    primary = [r["verdict"] for r in fair_rows.values()
               if r["verdict"] is not None and r["arena"] != "rotated"]
    # the robustness check: the fair table's rotated rows; where it has none (the book's,
    # grid.FAIR_ROWS), the first grid's, every frame trained for a fixed budget
    robust_from = "fair" if any(r["arena"] == "rotated" for r in fair_rows.values()) \
        else "first grid"
    robust = [r["verdict"] for r in (fair_rows if robust_from == "fair" else rows).values()
              if r["verdict"] is not None and r["arena"] == "rotated"]
    converged = [r["converged_verdict"] for r in fair_rows.values()
                 if r["converged_verdict"] is not None and r["arena"] != "rotated"]
    return {"rows": rows, "claim": overall(claim), "runs": len(results),
            "fair": {"rows": fair_rows, "claim": overall(primary),
                     "converged_claim": overall(converged),
                     "robustness": overall(robust), "robustness_from": robust_from,
                     "runs": len(fair)}}


def _marl_rows(results: list[dict]) -> dict:
    """The rows of :func:`marl_table` from some of its results."""
    rows: dict[str, dict] = {}
    for r in results:
        run = r["run"]
        cell_name = marl_row_name(run)
        row = rows.setdefault(cell_name, {"env": run["env"], "preset": run["preset"],
                                          "arena": run["arena"], "limit": r["limit"],
                                          "steps": run["steps"], "cap": run.get("cap"),
                                          "_runs": {}})
        row["_runs"].setdefault(marl_column_name(run), []).append(r)
    for name, row in rows.items():
        cells = {}
        columns = [f for f in FRAMES if f in row["_runs"]] + [
            c for c in row["_runs"] if c not in FRAMES]
        for column in columns:
            runs = row["_runs"][column]
            lengths = [length for r in runs
                       for length, ok in zip(r["episodes"]["length"], r["episodes"]["success"])
                       if ok]
            cells[column] = {
                "seeds": sorted(r["run"]["seed"] for r in runs),
                "success": interval([r["summary"]["success_rate"] for r in runs]),
                "length": interval([r["summary"]["length_mean"] for r in runs]),
                # objects brought home an episode (blocks, escapes, pucks placed): the progress
                # of teams that seldom finish
                "delivered": interval([r["summary"]["delivered"] for r in runs]),
                "paper_style": {"mean": float(np.mean(lengths)) if lengths else None,
                                "sd": float(np.std(lengths)) if lengths else None,
                                "paper_unit_mean": (float(np.mean(lengths)) / PAPER_UNIT
                                                    if lengths else None),
                                "paper_unit_sd": (float(np.std(lengths)) / PAPER_UNIT
                                                  if lengths else None),
                                "episodes": len(lengths),
                                "of": sum(len(r["episodes"]["length"]) for r in runs)},
                "train_minutes": float(np.mean([r["train"]["seconds"] or 0 for r in runs]) / 60),
            }
            if row["cap"] is not None:
                cells[column].update(_convergence_cell(runs))
        del row["_runs"]
        row["cells"] = cells
        length = {f: c["length"] for f, c in cells.items() if f in FRAMES}
        others = [length.get(f) for f in FRAMES if f != "world"]
        compared = "world" in length and len(length) > 1
        row["verdict"] = (compare(length.get("world"), others, higher_is_better=False)
                          if compared else None)
        row["why"] = (explain(length.get("world"), {f: length.get(f) for f in FRAMES
                                                    if f != "world"}, False)
                      if compared else None)
        row["p_world_better"] = {f: p_improvement(length.get("world"), length.get(f), False)
                                 for f in FRAMES if f != "world"}
        if row["cap"] is not None:  # the verdict again, over the converged teams alone
            done = {f: c["converged_length"] for f, c in cells.items() if f in FRAMES}
            row["converged_verdict"] = (compare(done.get("world"),
                                                [done.get(f) for f in FRAMES if f != "world"],
                                                higher_is_better=False)
                                        if compared else None)
        if compared and no_team_learned(row):  # timeouts: no race of teams to call
            row["verdict"] = "inconclusive"
            row["why"] = (f"no frame's teams learned the task (evaluation success below "
                          f"{LEARNED_SUCCESS} in every cell)")
            if row["cap"] is not None:
                row["converged_verdict"] = "inconclusive"
        row["min_seeds"] = verdicts.MIN_SEEDS  # the seeds a cell needs before the row is compared
        row["paper"] = PAPER_TABLE3.get(row["env"])
    return rows


def _convergence_cell(runs: list[dict]) -> dict:
    """A trained-until-flat cell's convergence and learning speed (:func:`marl_table`)."""
    speed = {}
    for threshold in runs[0]["train"]["steps_to_success"]:
        reached = [r["train"]["steps_to_success"][threshold] for r in runs
                   if r["train"]["steps_to_success"][threshold] is not None]
        speed[threshold] = {"reached": len(reached), "of": len(runs),
                            "agent_steps": interval(reached) if reached else None}
    # where the capped runs ended on their curves: the training success over the rule's
    # window, and the change of the fitted line across it (how much they were still climbing)
    capped = [r["train"]["convergence"] for r in runs if r["train"]["capped"]]
    capped_end = {k: interval([c[k] for c in capped if c[k] is not None])
                  for k in ("success", "change") if any(c[k] is not None for c in capped)}
    # the cell again over its converged teams alone: the check that a capped team, still
    # learning, does not decide the row's verdict
    done = [r["summary"]["length_mean"] for r in runs if not r["train"]["capped"]]
    trend = [c for c in map(_length_change, runs) if np.isfinite(c)]
    return {"capped": sorted(r["run"]["seed"] for r in runs if r["train"]["capped"]),
            "agent_steps": interval([r["train"]["agent_steps"] for r in runs]),
            "steps_to_success": speed, "capped_end": capped_end,
            "converged_length": interval(done) if done else None,
            "length_change": interval(trend) if trend else None}


def _length_change(result: dict) -> float:
    """How much a fair run's training episode length still changed across its rule's window
    (a fitted line, in decisions), from the learning curve its result keeps: its last
    curriculum stage only (:func:`~hevbook.marl.poca.train.final_stage_rows`), whose lengths are
    of the task the run is evaluated on."""
    from ..marl.poca import final_stage_rows

    curve = result["train"]["curve"]
    stages = len(dict(result["run"].get("settings", ())).get("curriculum", ())) or 1
    rows = final_stage_rows([{"agent_steps": a, "length": n, "stage": st} for a, n, st in
                             zip(curve["agent_steps"], curve["length"],
                                 curve.get("stage") or [0] * len(curve["agent_steps"]))],
                            stages)
    window = result["train"].get("rule", {}).get("window", ConvergenceRule().window)
    return window_change(rows, "length", window)["change"] if rows else float("nan")


def loop_table(results: list[dict]) -> dict:
    """The closed loop from loop results: per env, each variant's success rate and episode
    length across team seeds, the length differences the loop is about (per seed, then an
    interval), the IoU of the maps the teams acted on, and a reading (:func:`loop_reading`).

    The differences are in decisions an episode, per seed: ``length_cost`` is predicted minus
    ground truth (the price of perception), ``blind_cost`` blind minus ground truth (what the map
    is worth to the team), ``predicted_vs_blind`` predicted minus blind (below 0: the predicted
    map is worth more than none).

    Args:
        results: loop results (:func:`load_results`).

    Returns:
        ``{"rows": {cell: {"env", "preset", "limit", "grounding", "variants": {variant:
        {"success", "length"}}, "length_cost", "blind_cost", "predicted_vs_blind", "map_iou",
        "reading", "model"}}, "runs": n}``; the teams on a grounded model's maps form a row
        of their own, ``ENV-grounded`` (``grounding`` ``"estimated"``, ``"none"`` for the
        paper's variant), whose ``model`` also holds the model's report scores and pose errors.
    """
    rows: dict[str, dict] = {}
    for r in results:
        team = r["run"]["team"]
        # the teams on a grounded model's maps are a row of their own (ENV-grounded)
        grounding = r["run"].get("perception", {}).get("grounding", "none")
        cell = marl_row_name(team) + ("-grounded" if grounding == "estimated" else "")
        rows.setdefault(cell, {"env": team["env"], "preset": team["preset"],
                               "limit": r["limit"], "grounding": grounding,
                               "_runs": []})["_runs"].append(r)
    for row in rows.values():
        runs = row.pop("_runs")
        variants = sorted({v for r in runs for v in r["variants"]},
                          key=["ground_truth", "predicted", "blind"].index)
        row["seeds"] = sorted(r["run"]["team"]["seed"] for r in runs)
        row["variants"] = {v: {"success": interval([r["variants"][v]["summary"]["success_rate"]
                                                    for r in runs]),
                               "length": interval([r["variants"][v]["summary"]["length_mean"]
                                                   for r in runs])}
                           for v in variants}
        for key, (a, b) in LOOP_DIFFERENCES.items():
            if {a, b} <= set(variants):
                row[key] = interval([r["variants"][a]["summary"]["length_mean"]
                                     - r["variants"][b]["summary"]["length_mean"]
                                     for r in runs])
        keys = sorted({k for r in runs for k in r["variants"].get("predicted", {})
                       .get("map_iou", {})})
        row["map_iou"] = {k: interval([r["variants"]["predicted"]["map_iou"][k] for r in runs])
                          for k in keys}
        row["reading"] = loop_reading(row)
        row["model"] = runs[0]["model"]
    return {"rows": rows, "runs": len(results)}


#: the length differences of :func:`loop_table`: name -> (variant, minus variant).
LOOP_DIFFERENCES = {"length_cost": ("predicted", "ground_truth"),
                    "blind_cost": ("blind", "ground_truth"),
                    "predicted_vs_blind": ("predicted", "blind")}


def _sign(iv: dict | None) -> int | None:
    """+1 or -1 when the whole interval is above or below 0, 0 when it holds 0."""
    if iv is None:
        return None
    return 1 if iv["low"] > 0 else -1 if iv["high"] < 0 else 0


def loop_reading(row: dict) -> list[str]:
    """What one env's closed loop says, decided by intervals only (as the tables' verdicts).

    Three questions, each answered only when the interval of its per-seed difference of
    episode lengths lies wholly on one side of 0 and the env has
    :data:`~hevbook.experiments.verdicts.MIN_SEEDS` seeds: does acting on the predicted map cost decisions (``length_cost``); does the team use the
    map at all, i.e. is it slower blind (``blind_cost``); and is the predicted map worth more
    than none (``predicted_vs_blind``).

    Args:
        row: a row of :func:`loop_table` (its differences computed).

    Returns:
        One sentence per question.
    """
    n = len(row["seeds"])
    if n < verdicts.MIN_SEEDS:
        return [f"{n} team seed{'s' if n != 1 else ''}, below the {verdicts.MIN_SEEDS} needed for a "
                "reading"]
    price = {1: "acting on the predicted map costs decisions (interval above 0)",
             0: "no price of perception the interval can tell from 0",
             -1: "the predicted map is faster than the ground truth (interval below 0)"}
    worth = {1: "the team uses the map: blind, it is slower (interval above 0)",
             0: "the team is no slower blind: its episode length does not rest on the "
                "channels the map fills",
             -1: "the team is faster blind than on the ground truth (interval below 0)"}
    versus = {-1: "the predicted map is worth more than none (interval below 0)",
              0: "the predicted map cannot be told from none",
              1: "the predicted map is worse than none: a wrong map misleads more than an "
                 "empty one (interval above 0)"}
    out = []
    for key, phrases in (("length_cost", price), ("blind_cost", worth),
                         ("predicted_vs_blind", versus)):
        sign = _sign(row.get(key))
        if sign is not None:
            out.append(phrases[sign])
    return out


def loop_markdown(table: dict) -> str:
    """The closed loop as Markdown: each variant's success and length per env.

    Args:
        table: from :func:`loop_table`.
    """
    lines = ["| env (preset) | team input | success | length (timeouts at the limit) |",
             "|---" * 4 + "|"]
    for name, row in table["rows"].items():
        for variant, cell in row["variants"].items():
            lines.append(f"| {name} ({row['preset']}) | {variant.replace('_', ' ')} | "
                         f"{_fmt(cell['success'], 1, 2)} | {_fmt(cell['length'])} |")
    lines.append("")
    for name, row in table["rows"].items():
        cost = row.get("length_cost")
        iou = row["map_iou"].get("iou@0.4")
        lines.append(f"* {name}: the predicted map costs {_fmt(cost)} decisions an episode, "
                     f"acting blind {_fmt(row.get('blind_cost'))}; the maps the teams acted on "
                     f"scored IoU {_fmt(iou, 100)} % at 0.4. Reading: "
                     + "; ".join(row["reading"]) + ".")
    return "\n".join(lines) + "\n"


def _fmt(iv: dict | None, scale: float = 1.0, digits: int = 1) -> str:
    if iv is None:
        return "-"
    return (f"{scale * iv['iqm']:.{digits}f} [{scale * iv['low']:.{digits}f}, "
            f"{scale * iv['high']:.{digits}f}] (n={iv['n']})")


def perception_markdown(table: dict, per_class: bool = True) -> str:
    """Table 2 as Markdown: pooled IoU (%) per frame beside the paper, then per class; then
    Table 2 again (:func:`report_markdown`) where the table holds runs with a report (without
    any runs of the first grid, Table 2 again alone).

    Args:
        table: from :func:`perception_table`.
        per_class: whether to include the per-class table (a row per dataset, frame and class;
            a page that draws the classes as figures leaves it out).
    """
    lines = ["| dataset | " + " | ".join(FRAMES) + " | paper (world / ego / ego_forward) "
             "| verdict |", "|---" * (len(FRAMES) + 3) + "|"]
    for name, row in table["rows"].items():
        cells = [_fmt(row["cells"].get(f, {}).get("model", {}).get("iou@0.4"), 100)
                 for f in FRAMES]
        paper = " / ".join(f"{row['paper'][f]:.1f}" for f in FRAMES) if row["paper"] else "-"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {paper} | {row['verdict']} |")
    if per_class:
        lines += ["", "Per class, IoU at 0.4 (%): HEV-CVT / map prior / empty", "",
                  "| dataset | frame | class | HEV-CVT | map prior | held-out colours (HEV-CVT / "
                  "prior) |", "|---" * 6 + "|"]
    for name, row in (table["rows"] if per_class else {}).items():
        for frame, cell in row["cells"].items():
            for c in ["pooled"] + row["classes"]:
                key = "iou@0.4" if c == "pooled" else f"iou@0.4/{c}"
                held = "-"
                if "heldout" in cell:
                    held = (f"{_fmt(cell['heldout']['model'][key], 100)} / "
                            f"{_fmt(cell['heldout']['prior'][key], 100)}")
                lines.append(f"| {name} | {frame} | {c} | {_fmt(cell['model'][key], 100)} | "
                             f"{_fmt(cell['prior'][key], 100)} | {held} |")
    lines += ["", f"Claim (world-centric beats both ego frames, pooled): **{table['claim']}**; "
              f"on the moving classes: **{table['moving_classes']}**.", ""]
    for name, row in table["rows"].items():
        lines.append(f"* {name}: pooled **{row['verdict']}** ({row['why']}); " + "; ".join(
            f"{c}: world beats the map prior **{m['world_beats_prior']}** ({m['why_prior']}), "
            f"beats the ego frames **{m['world_beats_ego']}** ({m['why_ego']})"
            for c, m in row["moving"].items()))
    first = "\n".join(lines) + "\n"
    again = table.get("report") or {}
    if not again.get("rows"):
        return first
    return (first + "\n" if table["rows"] else "") + report_markdown(again)


def marl_markdown(table: dict, fair: bool = True) -> str:
    """Table 3 as Markdown: success, episode length and objects delivered per frame beside the
    paper; then the fair table (:func:`marl_table`'s ``"fair"``, :func:`fair_markdown`) with
    each cell's convergence and learning speed.

    Args:
        table: from :func:`marl_table`.
        fair: also the fair table, where it has runs.
    """
    lines = _marl_rows_markdown(table["rows"])
    lines += ["", f"Claim (world-centric teams finish sooner): **{table['claim']}**.", ""]
    lines += _marl_verdicts(table["rows"])
    rows = (table.get("fair") or {}).get("rows")
    if fair and rows:
        lines += ["", fair_markdown(table["fair"])]
    return "\n".join(lines) + "\n"


def fair_markdown(fair: dict) -> str:
    """The fair Table 3 (:func:`marl_table`'s ``"fair"``) as Markdown: the rows as in Table 3,
    then each cell's convergence and learning speed, then the verdicts.

    Args:
        fair: ``marl_table(...)["fair"]``.
    """
    lines = ["Fair Table 3 (every frame on the same arena, teams trained until their training "
             "success is flat or their cap):", ""]
    lines += _marl_rows_markdown(fair["rows"])
    lines += ["", "| row | column | capped (seeds) | thousands of agent steps trained | "
              "thousands of agent steps to a training success of 0.5 (seeds that got there) | "
              "to 0.8 |", "|---" * 6 + "|"]
    for name, row in fair["rows"].items():
        for column, cell in row["cells"].items():
            speed = [f"{_fmt(s['agent_steps'], 1e-3, 0)} ({s['reached']}/{s['of']})"
                     if s["agent_steps"] else f"- (0/{s['of']})"
                     for s in cell["steps_to_success"].values()]
            capped = (f"{len(cell['capped'])} of {len(cell['seeds'])} (seed"
                      f"{'s' if len(cell['capped']) > 1 else ''} "
                      f"{', '.join(map(str, cell['capped']))})" if cell["capped"] else
                      f"0 of {len(cell['seeds'])}")
            lines.append(f"| {name} | {column} | {capped} | "
                         f"{_fmt(cell['agent_steps'], 1e-3, 0)} | " + " | ".join(speed)
                         + " |")
    lines += ["", f"Claim on the primary rows (arena fixed): **{fair['claim']}**, over their "
              f"converged teams alone: **{fair['converged_claim']}**; on the rotated rows"
              + (" (the first grid's, every frame trained for a fixed budget)"
                 if fair.get("robustness_from") == "first grid" else "")
              + f": **{fair['robustness']}**.", ""]
    lines += _marl_verdicts(fair["rows"])
    return "\n".join(lines) + "\n"


def _marl_rows_markdown(rows: dict) -> list[str]:
    lines = ["| env (preset, arena) | frame | success | length, decisions (timeouts at the "
             "limit) | delivered an episode | paper-style mean +- sd, in the paper's unit | "
             "paper (full task) | P(world shorter) |", "|---" * 8 + "|"]
    for name, row in rows.items():
        for frame, cell in row["cells"].items():
            ps = cell["paper_style"]
            style = (f"{ps['paper_unit_mean']:.1f} +- {ps['paper_unit_sd']:.1f} "
                     f"({ps['episodes']}/{ps['of']})"
                     if ps["mean"] is not None else f"- (0/{ps['of']})")
            paper = (f"{row['paper'][frame][0]:.1f} +- {row['paper'][frame][1]:.1f}"
                     if row["paper"] and frame in row["paper"] else "-")
            p = row["p_world_better"].get(frame)
            lines.append(f"| {row['env']} ({row['preset']}, {row['arena']}) | {frame} | "
                         f"{_fmt(cell['success'], 1, 2)} | {_fmt(cell['length'])} | "
                         f"{_fmt(cell['delivered'], 1, 2)} | {style} | "
                         f"{paper} | {'-' if p is None else f'{p:.2f}'} |")
    return lines


def _marl_verdicts(rows: dict) -> list[str]:
    lines = []
    for name, row in rows.items():
        if row["verdict"] is None:
            continue
        if no_team_learned(row):
            # every team timed out: no comparison, whatever the intervals of the timeouts say
            lines.append(f"* {name}: **no team learned the task** at this budget (evaluation "
                         f"success below {LEARNED_SUCCESS} in every cell)")
        else:
            lines.append(f"* {name}: **{row['verdict']}** ({row['why']})")
    return lines


def write_summary(results_dir: str, kind: str) -> dict:
    """Summarise a results directory's runs of one kind into ``table2.json`` / ``table2.md``
    (perception), ``table3.json`` / ``table3.md`` (marl) or ``loop.json`` / ``loop.md`` beside
    them.

    Args:
        results_dir: the results directory.
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.

    Returns:
        The table.
    """
    from .storage import write_json

    results = load_results(results_dir, kind)
    if kind == "perception":
        table, md, stem = perception_table(results), perception_markdown, "table2"
    elif kind == "marl":
        table, md, stem = marl_table(results), marl_markdown, "table3"
    else:
        table, md, stem = loop_table(results), loop_markdown, "loop"
    write_json(os.path.join(results_dir, stem + ".json"), table)
    from ..data.format import write_atomic

    text = md(table)
    write_atomic(os.path.join(results_dir, stem + ".md"), lambda f: f.write(text.encode()))
    table["markdown"] = text
    return table
