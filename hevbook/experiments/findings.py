"""What the summaries of the grids say, in sentences: the verdicts of the paper's Table 2 and
Table 3 and of the closed loop, written from the figures, for the book's pages.

The book's intro and chapters 6 and 7 tell their results from these functions, so the prose
around the numbers is the prose of whatever results are committed: a changed result changes the
sentence, and no page repeats a number by hand. Every sentence is decided the way the tables
decide a verdict (:mod:`hevbook.experiments.tables`): by intervals that do not overlap.

The inputs are the summaries of :func:`~hevbook.experiments.tables.perception_table`,
:func:`~hevbook.experiments.tables.marl_table` and
:func:`~hevbook.experiments.tables.loop_table`, either computed from results or read back from
the ``table2.json``, ``table3.json`` and ``loop.json`` they were written to
(:func:`read_summaries`).
"""

from __future__ import annotations

import json
import os

from ..marl.convergence import ConvergenceRule
from .run_specs import FRAMES
from .verdicts import better

#: how an env is named in prose.
ENV_TITLES = {"push_block": "Push Block", "dungeon_escape": "Dungeon Escape",
              "planar_construction": "Planar Construction"}
#: how a frame is named in prose.
FRAME_TITLES = {"world": "world-centric", "ego": "ego-centric", "ego_forward": "ego-forward"}
#: the least evaluation success at which a frame's teams count as having learned a task
#: (:func:`no_team_learned`): below a tenth nearly every episode is a timeout, and lengths a few
#: decisions under the limit would be a race of timeouts, not of teams.
LEARNED_SUCCESS = 0.1
#: the summary files of a results directory: kind -> file name.
SUMMARY_FILES = {"perception": "table2.json", "marl": "table3.json", "loop": "loop.json"}


def read_summaries(results_dir: str) -> dict[str, dict]:
    """The summaries written by ``hevbook experiment KIND --summary`` into ``results_dir``.

    Args:
        results_dir: a results directory, e.g. ``results/experiments/book``.

    Returns:
        ``{"perception": table2, "marl": table3, "loop": loop}``.

    Raises:
        FileNotFoundError: when a summary file is missing, naming it.
    """
    out = {}
    for kind, name in SUMMARY_FILES.items():
        path = os.path.join(results_dir, name)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no {kind} summary {path!r}; write it with "
                                    f"`hevbook experiment {kind} --summary`")
        with open(path) as f:
            out[kind] = json.load(f)
    return out


def _and(items: list[str]) -> str:
    items = list(items)
    if len(items) <= 1:
        return "".join(items)
    return ", ".join(items[:-1]) + " and " + items[-1]


def interval_text(iv: dict, scale: float = 1.0, digits: int = 1, unit: str = "") -> str:
    """An interval as prose: ``"54.2 % [53.4, 54.7]"``.

    Args:
        iv: ``{"iqm", "low", "high"}``.
        scale: multiplies every figure (100 for a share shown in %).
        digits: decimals.
        unit: written after the IQM, e.g. ``" %"``.
    """
    return (f"{scale * iv['iqm']:.{digits}f}{unit} [{scale * iv['low']:.{digits}f}, "
            f"{scale * iv['high']:.{digits}f}]")


def dataset_title(name: str, row: dict) -> str:
    """A Table 2 row (a dataset) or a Table 3 row named in prose, e.g. "Push Block (arena
    fixed)".

    Args:
        name: the row's key, e.g. ``"push_block-fixed"``.
        row: the row (its ``env``, and ``options`` or ``arena``).
    """
    title = ENV_TITLES.get(row["env"], row["env"])
    if row["env"] != "push_block":
        return title
    fixed = (row.get("arena") == "fixed" or name.endswith("-fixed")
             or row.get("options", {}).get("rotate_arena") is False)
    return f"{title} (arena {'fixed' if fixed else 'rotated'})"


def no_team_learned(row: dict) -> bool:
    """Whether no frame's teams of a Table 3 row learned the task: in every cell, the interval
    of the evaluation success lies below :data:`LEARNED_SUCCESS`.

    Such a row compares timeouts: nearly every length is the step limit, so a cell whose
    teams were lucky in one episode of a hundred would look a few decisions quicker, and
    "inconclusive" would suggest that more seeds could settle what is a budget too small to
    learn the task (:func:`~hevbook.experiments.tables.marl_table` gives it no verdict of
    its intervals).

    Args:
        row: a row of :func:`~hevbook.experiments.tables.marl_table`.
    """
    cells = row["cells"].values()
    return bool(cells) and all(c["success"]["high"] < LEARNED_SUCCESS for c in cells)


def _against(world: str, others: list[tuple[str, str]]) -> str:
    return f"{world} world-centric against " + _and([f"{v} {FRAME_TITLES[f]}" for f, v in others])


def perception_findings(table: dict) -> dict:
    """Table 2 in sentences: the paper's claim, and what the finished runs say of it.

    Args:
        table: from :func:`~hevbook.experiments.tables.perception_table` (or ``table2.json``).

    Returns:
        ``{"verdict", "paper", "found": [sentence, ...], "headline"}``: ``found`` has one
        sentence per kind of outcome (world-centric best, an ego frame best, overlapping), then
        one on the classes that move.
    """
    groups: dict[str, list[str]] = {"reproduced": [], "not reproduced": [], "inconclusive": []}
    for name, row in table["rows"].items():
        cells = {f: c["model"]["iou@0.4"] for f, c in row["cells"].items()}
        if "world" not in cells:
            continue
        others = [(f, f"{100 * cells[f]['iqm']:.1f} %") for f in FRAMES if f in cells and
                  f != "world"]
        groups[row["verdict"]].append(f"{dataset_title(name, row)}: "
                                      + _against(f"{100 * cells['world']['iqm']:.1f} %", others))
    found = []
    if groups["reproduced"]:
        found.append("The world-centric model scores best, whole intervals apart, on "
                     + "; ".join(groups["reproduced"]) + ".")
    if groups["not reproduced"]:
        found.append("An ego frame scores better, whole intervals apart, on "
                     + "; ".join(groups["not reproduced"]) + ".")
    if groups["inconclusive"]:
        found.append("The intervals overlap on " + "; ".join(groups["inconclusive"]) + ".")
    moving = [m["world_beats_ego"] for r in table["rows"].values() for m in r["moving"].values()]
    wins = sum(v == "reproduced" for v in moving)
    losses = sum(v == "not reproduced" for v in moving)
    if moving:
        found.append(f"On the classes that move (agents, blocks, pucks, the dragon, the key) the "
                     f"world-centric model beats both ego frames in {wins} of {len(moving)} "
                     f"comparisons and loses to one in {losses}.")
    n_best = len(groups["reproduced"])
    return {"verdict": table["claim"],
            "paper": "HEV-CVT predicts the map best in the world-centric frame, in all three "
                     "environments (one model per cell)",
            "found": found,
            "headline": f"{table['claim']}: the world-centric model is best in {n_best} of "
                        f"{len(table['rows'])} datasets"}


def report_findings(report: dict) -> dict:
    """Table 2 again in sentences: what the grounded model's verdicts decide, under the table's
    headline rule, row by row.

    Args:
        report: ``table2.json``'s ``report`` (:func:`~hevbook.experiments.tables.report_table`).

    Returns:
        ``{"verdict", "moving", "found": [sentence, ...]}``: the claim pooled and on the moving
        classes, and a sentence for each row where a comparison is decided (world-centric
        against both ego frames, world-centric against the map prior); a last sentence says how
        many rows decide nothing, too few seeds or no frames to compare.
    """
    found, undecided = [], 0
    for name, row in report["rows"].items():
        rule = row["verdicts"].get(report["headline_rule"])
        if rule is None:
            continue
        title, told = dataset_title(name, row), []
        ego = {c: m["world_beats_ego"] for c, m in rule["moving"].items()}
        if row["compares_frames"] and (rule["verdict"] != "inconclusive"
                                       or set(ego.values()) != {"inconclusive"}):
            told.append(f"world-centric against both ego frames, pooled **{rule['verdict']}**, "
                        + _and([f"on {c} **{v}**" for c, v in ego.items()]))
        beaten = [c for c, m in rule["moving"].items() if m["world_beats_prior"] == "reproduced"]
        if beaten:
            told.append(f"the world-centric model beats the map prior on {_and(beaten)}, whole "
                        "intervals apart")
        if told:
            found.append(f"On {title}: " + "; ".join(told) + ".")
        else:
            undecided += 1
    if undecided:
        rows = "One more row decides" if undecided == 1 else f"{undecided} more rows decide"
        found.append(f"{rows} nothing: too few seeds, or the world frame alone.")
    return {"verdict": report["claim"], "moving": report["moving_classes"], "found": found}


def _row_title(row: dict) -> str:
    # the first Table 3 rotated every arena but Push Block's fixed row; the fair one says it
    shown = row["env"] == "push_block" or (row.get("cap") is not None and row["arena"] != "none")
    where = f", arena {row['arena']}" if shown else ""
    return f"{ENV_TITLES.get(row['env'], row['env'])} (preset `{row['preset']}`{where})"


def _frame_sentences(rows: dict) -> tuple[list[str], list[str], list[str]]:
    """Each compared row of a Table 3 in a sentence: ``(sentences, unlearned rows, rows where
    world-centric teams finish sooner)``; the frames' own columns only, not the ablations."""
    found, unlearned, better_rows = [], [], []
    for name, row in rows.items():
        if row["verdict"] is None:
            continue
        title = _row_title(row)
        lengths = {f: c["length"] for f, c in row["cells"].items() if f in FRAMES}
        if no_team_learned(row):
            unlearned.append(name)
            best = max(c["success"]["high"] for c in row["cells"].values())
            ended = (f"no frame's team finished an evaluation episode, every episode ran to "
                     f"the {row['limit']}-decision limit" if best == 0 else
                     f"no frame's teams finished a tenth of their evaluation episodes (a "
                     f"success of {best:.2f} at most), nearly every episode ran to the "
                     f"{row['limit']}-decision limit")
            found.append(f"On {title}, no team learned the task at this budget "
                         f"({row['steps']:,} agent steps): {ended}, so the frames cannot be "
                         "compared.")
            continue
        if "world" not in lengths:
            continue
        others = [(f, f"{lengths[f]['iqm']:.1f}") for f in FRAMES if f in lengths and f != "world"]
        text = _against(f"{lengths['world']['iqm']:.1f}", others)
        need = row.get("min_seeds", 1)  # marl_table says; a row built by hand may not
        few = {f: c["n"] for f, c in lengths.items() if c["n"] < need}
        if few:  # an interval of one or two runs says nothing: no comparison yet
            seeds = _and([f"{FRAME_TITLES[f]} {n}" for f, n in few.items()])
            found.append(f"On {title}, too few seeds have finished to compare ({text} decisions "
                         f"so far; seeds: {seeds}, of the {need} a verdict needs).")
            continue
        faster = [FRAME_TITLES[f] for f in FRAMES if f in lengths and f != "world"
                  and better(lengths[f], lengths["world"], higher_is_better=False)]
        if row["verdict"] == "reproduced":
            found.append(f"On {title}, world-centric teams finish sooner, whole intervals apart "
                         f"({text} decisions).")
            better_rows.append(name)
        elif faster:
            found.append(f"On {title}, {_and(faster)} teams finish sooner than world-centric ones, "
                         f"whole intervals apart ({text} decisions an episode).")
        else:
            found.append(f"On {title}, the intervals overlap ({text} decisions).")
    return found, unlearned, better_rows


def marl_findings(table: dict) -> dict:
    """Table 3 in sentences: the paper's claim, and what the finished runs say of it.

    A row where no team finished an episode is told as such (:func:`no_team_learned`), not as
    an inconclusive comparison; a row trained only in the world frame (Push Block with the arena
    fixed) is compared with the world-frame teams of the rotated arena.

    Args:
        table: from :func:`~hevbook.experiments.tables.marl_table` (or ``table3.json``).

    Returns:
        ``{"verdict", "paper", "found": [sentence, ...], "headline", "unlearned": [row name],
        "arena": {"fixed", "rotated"} or None}``.
    """
    found, unlearned, better_rows = _frame_sentences(table["rows"])
    arena = None
    fixed, rotated = table["rows"].get("push_block-fixed"), table["rows"].get("push_block")
    if fixed and rotated and "world" in fixed["cells"] and "world" in rotated["cells"]:
        a, b = fixed["cells"]["world"]["length"], rotated["cells"]["world"]["length"]
        arena = {"fixed": a, "rotated": b}
        found.append(f"World-frame Push Block teams take {interval_text(a)} decisions with the "
                     f"arena fixed (the paper's setting) and {interval_text(b)} with it rotated "
                     "at each reset.")
    compared = [n for n, r in table["rows"].items() if r["verdict"] is not None
                and n not in unlearned]
    headline = (f"{table['claim']}: world-centric teams finish sooner in {len(better_rows)} of "
                f"the {len(compared)} environments where teams learned")
    if unlearned:
        names = _and([ENV_TITLES.get(table["rows"][n]["env"], n) for n in unlearned])
        headline += f"; in {names} no team learned the task"
    return {"verdict": table["claim"],
            "paper": "MA-POCA teams that observe world-centric grids finish sooner than "
                     "ego-centric ones, in all three environments (one team per cell, "
                     "timeouts left out)",
            "found": found, "unlearned": unlearned, "arena": arena,
            "headline": headline}


#: the ablations of the fair Table 3 in prose: column -> (what it is, the column it varies)
ABLATION_TITLES = {"ego-half": ("ego-centric grids of half the extent", "ego"),
                   "world-turn": ("world-centric grids with the turning controller", "world"),
                   "ego-compass": ("ego-centric grids with the compass controller", "ego")}


def column_title(column: str) -> str:
    """A Table 3 column in a few words: a frame (:data:`FRAME_TITLES`) or an ablation
    (``"ego-centric, half extent"``).

    Args:
        column: ``"world"``, ``"ego"``, ``"ego_forward"`` or an ablation's column
            (:data:`ABLATION_TITLES`).
    """
    if column in FRAME_TITLES:
        return FRAME_TITLES[column]
    return _COLUMN_SHORT.get(column, column)


_COLUMN_SHORT = {"ego-half": "ego-centric, half extent", "world-turn": "world-centric, turning",
                 "ego-compass": "ego-centric, compass"}


def fair_marl_findings(table: dict) -> dict:
    """The fair Table 3 (:func:`~hevbook.experiments.tables.marl_table`'s ``"fair"``) in
    sentences: the verdict on its primary rows (every frame on the fixed arena, teams trained
    until flat), the rotated rows as a robustness check, which cells hit their cap before going
    flat, the learning speed, and the ablations against the cells they vary.

    Args:
        table: from :func:`~hevbook.experiments.tables.marl_table` (or ``table3.json``).

    Returns:
        ``{"verdict", "robustness", "found": [sentence, ...], "speed": [sentence, ...],
        "ablations": [sentence, ...], "capped": [(row, column, seeds)], "headline"}``; empty
        lists and ``"inconclusive"`` verdicts before any fair run has finished.
    """
    fair = table.get("fair") or {"rows": {}, "claim": "inconclusive",
                                 "robustness": "inconclusive"}
    rows = fair["rows"]
    found, unlearned, better_rows = _frame_sentences(rows)
    capped = [(name, column, cell["capped"]) for name, row in rows.items()
              for column, cell in row["cells"].items() if cell.get("capped")]
    for name, column, seeds in capped:
        end = rows[name]["cells"][column].get("capped_end", {})
        climb = (f" (they ended at a training success of "
                 f"{interval_text(end['success'], digits=2)}, the fitted line still changing by "
                 f"{interval_text(end['change'], digits=2)} across the rule's window)"
                 if {"success", "change"} <= set(end) else "")
        found.append(f"On {_row_title(rows[name])}, the {column_title(column)} teams of seed"
                     f"{'s' if len(seeds) > 1 else ''} {_and(map(str, seeds))} reached their "
                     f"cap ({rows[name]['cap']:,} agent steps) before their training success "
                     f"went flat{climb}: those cells compare teams that were still learning.")
    for name, row in rows.items():  # the rule judges the success; the length is the measure
        trend = {c: cell["length_change"] for c, cell in row["cells"].items()
                 if cell.get("length_change")}
        # falling, whole: the interval's top below zero as the sentence prints it (0.1)
        falling = [column_title(c) for c, iv in trend.items() if iv["high"] < -0.05]
        if not falling:
            continue
        who = ("every column's teams" if len(falling) == len(trend)
               else f"the {_and(falling)} teams")
        found.append(f"On {_row_title(row)}, the training episode length still changed across "
                     f"the rule's window (the last {100 * ConvergenceRule().window:.0f} % of "
                     "each run): "
                     + "; ".join(f"{column_title(c)} {interval_text(iv)}"
                                 for c, iv in trend.items())
                     + f" decisions. The rule judges the success alone, so {who} were still "
                     "getting faster when they stopped.")
    for name, row in rows.items():  # a capped team is still learning: does it decide the row?
        lengths = {f: c for f, c in row["cells"].items() if f in FRAMES}
        need = row.get("min_seeds", 1)
        if (row["verdict"] is None or row.get("converged_verdict") is None
                or not any(c.get("capped") for c in lengths.values())
                or any(c["length"]["n"] < need for c in lengths.values())):
            continue
        seeds = _and([f"{FRAME_TITLES[f]} {len(c['seeds']) - len(c['capped'])} of "
                      f"{len(c['seeds'])}" for f, c in lengths.items()])
        if any(len(c["seeds"]) - len(c["capped"]) < need for c in lengths.values()):
            found.append(f"Over the converged teams of {_row_title(row)} alone (seeds: {seeds})"
                         f", the verdict cannot be taken again yet: a cell needs {need}.")
            continue
        same = ("the same verdict" if row["converged_verdict"] == row["verdict"]
                else "a different verdict")
        found.append(f"Over the converged teams of {_row_title(row)} alone (seeds: {seeds}), "
                     f"the row reads {row['converged_verdict']}: {same}.")
    speed = []
    for name, row in rows.items():
        parts = []
        for frame in FRAMES:
            cell = row["cells"].get(frame)
            if cell is None or "steps_to_success" not in cell:
                continue
            s = cell["steps_to_success"].get("0.5")
            if s is None:
                continue
            parts.append(f"{FRAME_TITLES[frame]} {interval_text(s['agent_steps'], 1e-3, 0)} k "
                         f"({s['reached']} of {s['of']} seeds)" if s["agent_steps"] else
                         f"{FRAME_TITLES[frame]} never (0 of {s['of']} seeds)")
        if parts:
            speed.append(f"On {_row_title(row)}, agent steps to a training success of 0.5: "
                         + "; ".join(parts) + ".")
    ablations = []
    for name, row in rows.items():
        for column, (what, base) in ABLATION_TITLES.items():
            cell, ref = row["cells"].get(column), row["cells"].get(base)
            if cell is None or ref is None:
                continue
            a, b = cell["length"], ref["length"]
            need = row.get("min_seeds", 1)
            if min(a["n"], b["n"]) < need:  # as for the frames: no comparison of one or two
                ablations.append(f"On {_row_title(row)}, too few seeds of {what} have finished "
                                 f"to compare with {FRAME_TITLES[base]} teams ({a['iqm']:.1f} "
                                 f"against {b['iqm']:.1f} decisions so far; seeds: {a['n']} and "
                                 f"{b['n']}, of the {need} a comparison needs).")
                continue
            won, ref_won = cell["success"], ref["success"]
            if won["high"] == 0:  # lengths of timeouts alone: say so, not "later"
                ablations.append(f"On {_row_title(row)}, teams on {what} did not finish one "
                                 f"evaluation episode (every length the {row['limit']}-decision "
                                 f"limit), where {FRAME_TITLES[base]} teams finished "
                                 f"{interval_text(ref_won, digits=2)} of theirs in "
                                 f"{interval_text(b)} decisions.")
                continue
            if better(a, b, higher_is_better=False):
                how = "finish sooner than"
            elif better(b, a, higher_is_better=False):
                how = "finish later than"
            else:
                how = "are not told apart from"
            fewer = (f"; they also finish fewer of their episodes (success "
                     f"{interval_text(won, digits=2)} against {interval_text(ref_won, digits=2)})"
                     if better(ref_won, won, higher_is_better=True) else "")
            ablations.append(f"On {_row_title(row)}, teams on {what} {how} "
                             f"{FRAME_TITLES[base]} teams ({interval_text(a)} against "
                             f"{interval_text(b)} decisions){fewer}.")
    compared = [n for n, r in rows.items() if r["verdict"] is not None and n not in unlearned
                and r["arena"] != "rotated"]
    headline = (f"{fair['claim']}: world-centric teams finish sooner in "
                f"{len([n for n in better_rows if n in compared])} of the {len(compared)} "
                "primary rows where teams learned")
    return {"verdict": fair["claim"], "robustness": fair["robustness"], "found": found,
            "speed": speed, "ablations": ablations, "capped": capped, "headline": headline}


def _sign(iv: dict | None) -> int | None:
    if iv is None:
        return None
    return 1 if iv["low"] > 0 else -1 if iv["high"] < 0 else 0


def loop_findings(table: dict) -> dict:
    """The closed loop in sentences: what acting on the predicted map costs each env's teams.

    Args:
        table: from :func:`~hevbook.experiments.tables.loop_table` (or ``loop.json``).

    Returns:
        ``{"found": [sentence, ...], "headline"}``, one sentence per env.
    """
    found, costly = [], []
    for name, row in table["rows"].items():
        title = f"{ENV_TITLES.get(row['env'], row['env'])} (preset `{row['preset']}`)"
        v = row["variants"]
        if not {"ground_truth", "predicted"} <= set(v):
            continue
        text = (f"On {title}, the teams' success is {v['ground_truth']['success']['iqm']:.2f} on "
                f"the true grid and {v['predicted']['success']['iqm']:.2f} on the predicted map")
        cost, versus = _sign(row.get("length_cost")), _sign(row.get("predicted_vs_blind"))
        if cost == 1:
            costly.append(ENV_TITLES.get(row["env"], row["env"]))
            text += (f", which costs {interval_text(row['length_cost'])} decisions an episode")
        elif cost == 0:
            text += ", a difference of episode length the interval cannot tell from 0"
        if versus == -1:
            text += "; it is worth more than no map at all (blind teams are slower still)"
        elif versus == 1:
            text += "; it is worse than no map at all: blind, the same teams finish sooner"
        elif versus == 0:
            text += "; it cannot be told from no map at all"
        iou = row["map_iou"].get("iou@0.4")
        if iou is not None:
            text += f". The maps they acted on scored {100 * iou['iqm']:.1f} % IoU"
        found.append(text + ".")
    return {"found": found,
            "headline": ("acting on the predicted map costs decisions in "
                         + _and(costly) if costly else
                         "no env's teams are measurably slower on the predicted map")}


def findings_markdown(summaries: dict[str, dict]) -> str:
    """The book's verdicts as Markdown paragraphs, one per experiment (the intro's verdict
    paragraph).

    Args:
        summaries: from :func:`read_summaries`.

    Returns:
        Markdown: a paragraph each for Table 2, Table 2 again (where the grounded grid has
        results, :func:`report_findings`), Table 3 and the closed loop. Table 3's
        paragraph leads with the fair table's verdict (:func:`fair_marl_findings`) once one of
        its primary rows has finished runs, and tells the first grid's after it; before that,
        the first grid's alone.
    """
    perception = perception_findings(summaries["perception"])
    marl = marl_findings(summaries["marl"])
    loop = loop_findings(summaries["loop"])
    fair = fair_marl_findings(summaries["marl"])
    primary = [r for r in (summaries["marl"].get("fair") or {}).get("rows", {}).values()
               if r["verdict"] is not None and r["arena"] != "rotated"]
    if primary:
        # the fair table answers the paper's question; the first grid is told after it
        runs = summaries["marl"]["fair"]["runs"]
        table3 = (f"**Table 3, multi-agent training: {fair['verdict']}** (the fair table: every "
                  "frame on the paper's fixed arena, teams trained until their training success "
                  f"is flat; {runs} runs so far). The paper: {marl['paper']}. Here: "
                  + " ".join(fair["found"] + fair["speed"] + fair["ablations"])
                  + f" The first grid, which rotated the arena and stopped every team at a fixed "
                  f"budget, read {marl['verdict']}: " + " ".join(marl["found"]))
    else:
        table3 = (f"**Table 3, multi-agent training: {marl['verdict']}.** The paper: "
                  f"{marl['paper']}. Here, over several seeds and on smaller presets of the "
                  "tasks. " + " ".join(marl["found"]))
    table2 = [f"**Table 2, perception: {perception['verdict']}.** The paper: "
              f"{perception['paper']}. Here, over several seeds. " + " ".join(perception["found"])]
    report = summaries["perception"].get("report")
    if report and report["runs"]:
        again = report_findings(report)
        table2.append(
            "**Table 2 again, a model that localises: " + again["verdict"] + " pooled, "
            + again["moving"] + " on the classes that move.** The grounded HEV-CVT estimates "
            "each agent's pose from its own pictures and is never given one; every model and "
            "baseline is scored on fresh episodes by one rule (the verdicts here are those of IoU "
            "at 0.4 on all cells; chapter 6 gives the other rules). " + " ".join(again["found"]))
    return "\n\n".join(table2 + [
        table3,
        "**The closed loop, which the paper did not measure.** " + " ".join(loop["found"]),
    ]) + "\n"
