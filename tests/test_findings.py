"""hevbook.experiments.findings: the verdicts in sentences, decided by intervals; and the
figures' legend of class colours (hevbook.render.figures)."""

from __future__ import annotations

import json

import pytest

from hevbook.experiments import findings


def iv(iqm, low, high, n=5):
    return {"iqm": iqm, "low": low, "high": high, "n": n, "runs": [iqm] * n}


def marl_cell(length, success=(0.5, 0.4, 0.6)):
    return {"seeds": [0, 1, 2, 3, 4], "length": iv(*length), "success": iv(*success),
            "delivered": iv(*success)}


def marl_table(rows, claim="not reproduced"):
    return {"rows": rows, "claim": claim, "runs": 10}


def test_ego_faster_whole_is_told_with_the_faster_frame():
    row = {"env": "push_block", "preset": "tiny", "arena": "rotated", "limit": 50,
           "steps": 1000, "verdict": "not reproduced",
           "cells": {"world": marl_cell((32.0, 28.0, 35.0)), "ego": marl_cell((14.5, 13.0, 15.0)),
                     "ego_forward": marl_cell((27.0, 14.0, 42.0))}}
    told = findings.marl_findings(marl_table({"push_block": row}))
    text = " ".join(told["found"])
    # only the frame whose interval is wholly shorter is named as faster
    assert "ego-centric teams finish sooner" in text and "ego-forward teams" not in text
    assert "32.0 world-centric against 14.5 ego-centric and 27.0 ego-forward" in text
    assert told["unlearned"] == [] and told["arena"] is None


def test_a_row_where_every_team_timed_out_is_no_comparison():
    timeout = (300.0, 300.0, 300.0)
    row = {"env": "planar_construction", "preset": "book", "arena": "none", "limit": 300,
           "steps": 500_000, "verdict": "inconclusive",
           "cells": {f: marl_cell(timeout, (0.0, 0.0, 0.0)) for f in ("world", "ego")}}
    assert findings.no_team_learned(row)
    told = findings.marl_findings(marl_table({"planar_construction": row}))
    assert "no team learned the task at this budget" in told["found"][0]
    assert "inconclusive" not in " ".join(told["found"])
    assert told["unlearned"] == ["planar_construction"]
    assert "in Planar Construction no team learned the task" in told["headline"]
    # a lucky episode in a hundred is not learning; a tenth of them is
    row["cells"]["ego"]["success"] = iv(0.0, 0.0, 0.01)
    assert findings.no_team_learned(row)
    assert "a success of 0.01 at most" in " ".join(
        findings.marl_findings(marl_table({"planar_construction": row}))["found"])
    row["cells"]["ego"]["success"] = iv(0.1, 0.1, findings.LEARNED_SUCCESS)
    assert not findings.no_team_learned(row)


def test_a_race_of_timeouts_gets_no_verdict_of_its_intervals():
    from hevbook.experiments import tables

    # every world-centric team finishes one evaluation episode in a hundred, the others none:
    # the world-centric lengths are wholly shorter, but they are timeouts all the same
    results = [_fair_result(frame, seed, [150.0] * 99 + [60.0 if frame == "world" else 150.0],
                            success=[False] * 99 + [frame == "world"])
               for seed in range(5) for frame in ("world", "ego", "ego_forward")]
    table = tables.marl_table(results)
    row = table["fair"]["rows"]["push_block-coop-fixed"]
    assert row["cells"]["world"]["length"]["high"] < row["cells"]["ego"]["length"]["low"]
    assert findings.no_team_learned(row)
    assert row["verdict"] == row["converged_verdict"] == "inconclusive"
    assert "no frame's teams learned the task" in row["why"]
    told = findings.fair_marl_findings(table)
    assert told["verdict"] == "inconclusive"
    assert any("no team learned the task at this budget" in f for f in told["found"])
    assert "world-centric teams finish sooner" not in " ".join(told["found"])
    # the same row with teams that learned is compared
    learned = [_fair_result(frame, seed, [40.0 + 20 * (frame != "world")] * 10)
               for seed in range(5) for frame in ("world", "ego", "ego_forward")]
    assert tables.marl_table(learned)["fair"]["rows"]["push_block-coop-fixed"]["verdict"] == \
        "reproduced"


def test_fixed_and_rotated_arena_rows_are_put_side_by_side():
    fixed = {"env": "push_block", "preset": "tiny", "arena": "fixed", "limit": 50, "steps": 1,
             "verdict": None, "cells": {"world": marl_cell((11.6, 10.2, 20.3))}}
    rotated = {"env": "push_block", "preset": "tiny", "arena": "rotated", "limit": 50,
               "steps": 1, "verdict": "not reproduced",
               "cells": {"world": marl_cell((32.4, 28.0, 35.1)),
                         "ego": marl_cell((14.5, 13.1, 15.3))}}
    told = findings.marl_findings(marl_table({"push_block-fixed": fixed, "push_block": rotated}))
    assert told["arena"]["fixed"]["iqm"] == 11.6
    assert ("11.6 [10.2, 20.3] decisions with the arena fixed" in told["found"][-1]
            and "32.4 [28.0, 35.1] with it rotated" in told["found"][-1])


def test_perception_findings_group_the_datasets_by_verdict():
    def cell(x):
        return {"seeds": [0, 1, 2], "model": {"iou@0.4": iv(x, x - 0.01, x + 0.01, 3)}}

    rows = {"push_block-fixed": {"env": "push_block", "options": {"rotate_arena": False},
                                 "verdict": "reproduced", "moving": {},
                                 "cells": {"world": cell(0.54), "ego": cell(0.47)}},
            "dungeon_escape": {"env": "dungeon_escape", "options": {}, "verdict": "not reproduced",
                               "moving": {"key": {"world_beats_ego": "not reproduced"}},
                               "cells": {"world": cell(0.2), "ego": cell(0.34)}}}
    told = findings.perception_findings({"rows": rows, "claim": "not reproduced"})
    assert told["found"][0].startswith("The world-centric model scores best")
    assert "Push Block (arena fixed): 54.0 % world-centric against 47.0 % ego-centric" in \
        told["found"][0]
    assert "Dungeon Escape: 20.0 %" in told["found"][1]
    assert "in 0 of 1 comparisons and loses to one in 1" in told["found"][-1]
    assert told["headline"].startswith("not reproduced: the world-centric model is best in 1 of 2")


def test_report_findings_tell_only_the_comparisons_a_row_decides():
    def moving(ego, prior):
        return {"world_beats_ego": ego, "world_beats_prior": prior}

    def row(env, options, compares, verdict, classes):
        return {"env": env, "options": options, "compares_frames": compares,
                "frames": {"world": {"grounded": {"seeds": [0, 1, 2]}}},
                "verdicts": {"all@0.4": {"verdict": verdict, "moving": classes}}}

    rows = {"push_block-fixed-short": row(
                "push_block", {"rotate_arena": False}, True, "reproduced",
                {"agent": moving("not reproduced", "reproduced"),
                 "block": moving("inconclusive", "reproduced")}),
            "dungeon_escape-fixed-short": row(
                "dungeon_escape", {}, True, "inconclusive",
                {"dragon": moving("inconclusive", "reproduced")}),
            "push_block-rotated-short": row(
                "push_block", {"rotate_arena": True}, False, "inconclusive",
                {"agent": moving("inconclusive", "inconclusive")})}
    told = findings.report_findings({"rows": rows, "claim": "inconclusive",
                                     "moving_classes": "not reproduced",
                                     "headline_rule": "all@0.4"})
    assert (told["verdict"], told["moving"]) == ("inconclusive", "not reproduced")
    first, second, last = told["found"]
    assert first.startswith("On Push Block (arena fixed): world-centric against both ego frames, "
                            "pooled **reproduced**, on agent **not reproduced** and on block")
    assert "beats the map prior on agent and block" in first
    # frames undecided in Dungeon Escape: only the prior comparison is told
    assert second == ("On Dungeon Escape: the world-centric model beats the map prior on dragon, "
                      "whole intervals apart.")
    assert last == "One more row decides nothing: too few seeds, or the world frame alone."


def test_loop_findings_read_the_signs_of_the_intervals():
    row = {"env": "dungeon_escape", "preset": "book",
           "variants": {"ground_truth": {"success": iv(0.45, 0.3, 0.6)},
                        "predicted": {"success": iv(0.17, 0.1, 0.4)}},
           "length_cost": iv(134.4, 49.8, 208.7), "predicted_vs_blind": iv(160.0, 90.0, 200.0),
           "map_iou": {"iou@0.4": iv(0.022, 0.019, 0.027)}}
    told = findings.loop_findings({"rows": {"dungeon_escape": row}})
    text = told["found"][0]
    assert "costs 134.4 [49.8, 208.7] decisions" in text and "worse than no map" in text
    assert "2.2 % IoU" in text
    row["length_cost"] = iv(1.0, -2.0, 4.0)
    assert "cannot tell from 0" in findings.loop_findings({"rows": {"d": row}})["found"][0]


def test_read_summaries_names_a_missing_file(tmp_path):
    (tmp_path / "table2.json").write_text(json.dumps({"rows": {}}))
    with pytest.raises(FileNotFoundError, match="table3.json"):
        findings.read_summaries(str(tmp_path))


def test_class_legend_has_one_patch_per_class_and_refuses_unknown_ones():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hevbook.render.figures import class_legend

    fig, ax = plt.subplots()
    legend = class_legend(fig, ["agent", "goal", "block", "goal"])
    assert [t.get_text() for t in legend.get_texts()] == ["agent", "goal", "block"]
    with pytest.raises(ValueError, match="'lava'"):
        class_legend(ax, ["agent", "lava"])
    plt.close(fig)


def test_table2_for_the_page_can_leave_the_classes_to_the_figures():
    from pathlib import Path

    from hevbook.experiments import tables

    root = Path(__file__).resolve().parents[1] / "results" / "experiments" / "book"
    table = findings.read_summaries(str(root))["perception"]
    full, page = tables.perception_markdown(table), tables.perception_markdown(table, False)
    assert "Per class" in full and "Per class" not in page
    assert page.count("\n|") < full.count("\n|")
    for name, row in table["rows"].items():  # the verdicts stay
        assert f"* {name}: pooled **{row['verdict']}**" in page


def test_table3_for_the_page_says_no_team_learned_where_all_timed_out():
    from pathlib import Path

    from hevbook.experiments import tables

    root = Path(__file__).resolve().parents[1] / "results" / "experiments" / "book"
    table = findings.read_summaries(str(root))["marl"]
    page = tables.marl_markdown(table)
    timed_out = [name for name, row in table["rows"].items()
                 if row["verdict"] is not None and findings.no_team_learned(row)]
    assert timed_out, "no stored Table 3 row has every team timing out: nothing to check here"
    for name, row in table["rows"].items():
        if name in timed_out:
            assert f"* {name}: **no team learned the task**" in page
            assert f"* {name}: **inconclusive**" not in page


def _fair_result(frame, seed, lengths, variant="", arena="fixed", capped=False, reached=True,
                 success=True):
    """A fair run's result; ``success``: every episode's, or one per episode."""
    won = list(success) if isinstance(success, (list, tuple)) else [success] * len(lengths)
    return {"limit": 150, "run": {"env": "push_block", "frame": frame, "seed": seed,
                                  "preset": "coop", "arena": arena, "steps": 1000,
                                  "row": f"push_block-coop-{arena}", "variant": variant,
                                  "cap": 4000,
                                  "settings": [["curriculum", ["coop_warmup", "coop"]]]},
            "summary": {"success_rate": sum(won) / len(won),
                        "length_mean": sum(lengths) / len(lengths), "delivered": 2.0},
            "episodes": {"length": lengths, "success": won},
            "train": {"seconds": 30.0, "agent_steps": 4000 if capped else 2000,
                      "capped": capped,
                      "curve": {"agent_steps": [0, 1000, 2000], "stage": [1, 1, 1],
                                "length": [60.0, 60.0, 60.0]},
                      "convergence": {"success": 0.6 if capped else 0.99,
                                      "change": 0.1 if capped else 0.0},
                      "steps_to_success": {"0.5": 1500 + 100 * seed if reached else None,
                                           "0.8": None}}}


def test_the_fair_table_is_told_apart_with_its_speed_caps_and_ablations():
    from hevbook.experiments import tables

    results = []
    for seed in range(5):
        results += [_fair_result("world", seed, [40 + seed, 42]),
                    _fair_result("ego", seed, [60 + seed, 62], capped=seed == 3),
                    _fair_result("ego_forward", seed, [61, 63 + seed], reached=seed < 2),
                    _fair_result("ego", seed, [90 + seed, 92], variant="half"),
                    _fair_result("world", seed, [41 + seed, 42], variant="turn")]
    table = tables.marl_table(results)
    assert table["rows"] == {} and table["claim"] == "inconclusive"  # no first-grid runs
    told = findings.fair_marl_findings(table)
    assert told["verdict"] == "reproduced" and told["robustness"] == "inconclusive"
    assert told["headline"].startswith("reproduced: world-centric teams finish sooner in 1 of "
                                       "the 1 primary rows")
    assert told["capped"] == [("push_block-coop-fixed", "ego", [3])]
    assert any("seeds 3" in f or "seed 3" in f for f in told["found"])
    # how far the capped teams still had to go, from their curves
    assert any("ended at a training success of 0.60 [0.60, 0.60], the fitted line still "
               "changing by 0.10" in f for f in told["found"])
    (speed,) = told["speed"]
    assert "ego-forward" in speed and "(2 of 5 seeds)" in speed
    half, turn = told["ablations"]
    assert "half the extent finish later than ego-centric" in half
    assert "turning controller are not told apart from world-centric" in turn
    # before any fair run: nothing to tell, and no error
    empty = findings.fair_marl_findings({"rows": {}, "claim": "inconclusive", "runs": 0})
    assert empty["found"] == [] and empty["verdict"] == "inconclusive"


def test_without_a_fair_rotated_row_the_first_grids_rotated_rows_are_the_check():
    from hevbook.experiments import tables

    def first_grid(frame, seed, lengths):  # a first-grid run: no fair row, the arena rotated
        r = _fair_result(frame, seed, lengths, arena="rotated")
        r["run"] = {k: v for k, v in r["run"].items() if k not in ("row", "variant", "cap")}
        return r

    frames = (("world", 40), ("ego", 60), ("ego_forward", 61))
    fixed = [_fair_result(frame, seed, [base + seed, base + 2])
             for seed in range(3) for frame, base in frames]
    rotated = [first_grid(frame, seed, [base + seed, base + 2]) for seed in range(3)
               for frame, base in (("world", 70), ("ego", 30), ("ego_forward", 31))]
    table = tables.marl_table(fixed + rotated)
    assert table["rows"]["push_block"]["verdict"] == "not reproduced"
    assert table["fair"]["claim"] == "reproduced"
    assert table["fair"]["robustness"] == "not reproduced"
    assert table["fair"]["robustness_from"] == "first grid"
    assert "on the rotated rows (the first grid's, every frame trained for a fixed budget): " \
           "**not reproduced**" in tables.fair_markdown(table["fair"])
    # a fair rotated row, once it has runs, is the check instead
    fair_rotated = [_fair_result(frame, seed, [base + seed, base + 2], arena="rotated")
                    for seed in range(3) for frame, base in frames]
    table = tables.marl_table(fixed + rotated + fair_rotated)
    assert table["fair"]["robustness"] == "reproduced"
    assert table["fair"]["robustness_from"] == "fair"
    assert "(the first grid's" not in tables.fair_markdown(table["fair"])


def test_the_intro_leads_table3_with_the_fair_verdict_once_a_primary_row_has_runs():
    from pathlib import Path

    from hevbook.experiments import tables

    root = Path(__file__).resolve().parents[1] / "results" / "experiments" / "book"
    summaries = findings.read_summaries(str(root))
    results = []
    for seed in range(5):
        results += [_fair_result("world", seed, [40 + seed, 42]),
                    _fair_result("ego", seed, [60 + seed, 62]),
                    _fair_result("ego_forward", seed, [61, 63 + seed])]
    fair = tables.marl_table(results)["fair"]
    with_fair = {**summaries, "marl": {**summaries["marl"], "fair": fair}}
    text = findings.findings_markdown(with_fair)
    table3 = next(p for p in text.split("\n\n") if p.startswith("**Table 3"))
    assert table3.startswith("**Table 3, multi-agent training: reproduced** (the fair table")
    assert f"read {summaries['marl']['claim']}:" in table3  # the first grid's, after it
    # with no fair run, the first grid's verdict leads
    without = {**summaries, "marl": {**summaries["marl"], "fair": tables.marl_table([])["fair"]}}
    lead = next(p for p in findings.findings_markdown(without).split("\n\n")
                if p.startswith("**Table 3"))
    assert lead.startswith(f"**Table 3, multi-agent training: {summaries['marl']['claim']}.**")


def test_a_row_below_the_seeds_a_verdict_needs_is_not_compared_in_words():
    from hevbook.experiments import tables, verdicts

    results = [_fair_result(frame, seed, [40 + 30 * (frame != "world"), 42])
               for seed in range(2) for frame in ("world", "ego", "ego_forward")]
    table = tables.marl_table(results)
    row = table["fair"]["rows"]["push_block-coop-fixed"]
    assert row["min_seeds"] == verdicts.MIN_SEEDS == 3 and row["verdict"] == "inconclusive"
    (sentence,) = findings.fair_marl_findings(table)["found"]
    assert "too few seeds have finished to compare" in sentence and "whole" not in sentence
    assert "world-centric 2, ego-centric 2 and ego-forward 2, of the 3" in sentence


def test_the_verdict_is_checked_over_the_converged_teams_alone():
    from hevbook.experiments import tables

    results = []
    for seed in range(5):  # world seeds 3 and 4 hit their cap, still learning and slow
        slow = seed >= 3
        results += [_fair_result("world", seed, [100 + seed, 102] if slow else [40 + seed, 42],
                                 capped=slow),
                    _fair_result("ego", seed, [60 + seed, 62]),
                    _fair_result("ego_forward", seed, [61, 63 + seed])]
    table = tables.marl_table(results)
    row = table["fair"]["rows"]["push_block-coop-fixed"]
    assert row["verdict"] == "inconclusive" and row["converged_verdict"] == "reproduced"
    assert table["fair"]["converged_claim"] == "reproduced"
    world = row["cells"]["world"]
    assert world["converged_length"]["n"] == 3 and world["converged_length"]["high"] < 45
    assert row["cells"]["ego"]["converged_length"]["n"] == 5
    told = findings.fair_marl_findings(table)
    (check,) = [f for f in told["found"] if f.startswith("Over the converged teams")]
    assert "world-centric 3 of 5" in check and "reads reproduced: a different verdict" in check
    assert "over their converged teams alone: **reproduced**" in tables.fair_markdown(
        table["fair"])
    # with no capped team there is nothing to check: no sentence
    flat = tables.marl_table([r for r in results if not r["train"]["capped"]]
                             + [_fair_result("world", s, [40 + s, 42]) for s in (3, 4)])
    assert not any(f.startswith("Over the converged") for f in
                   findings.fair_marl_findings(flat)["found"])


def test_a_row_with_too_few_converged_teams_is_not_judged_again():
    from hevbook.experiments import tables

    results = [_fair_result(frame, seed, [40 + 30 * (frame != "world"), 42],
                            capped=frame == "world" and seed > 0)
               for seed in range(3) for frame in ("world", "ego", "ego_forward")]
    table = tables.marl_table(results)
    assert table["fair"]["rows"]["push_block-coop-fixed"]["verdict"] == "reproduced"
    (check,) = [f for f in findings.fair_marl_findings(table)["found"]
                if f.startswith("Over the converged")]
    assert "world-centric 1 of 3" in check and "cannot be taken again yet: a cell needs 3" in check


def test_lengths_still_falling_across_the_window_are_told():
    from hevbook.experiments import tables
    from hevbook.marl.convergence import window_change

    rows = [{"agent_steps": a, "length": 100 - a / 100} for a in range(0, 1001, 100)]
    fit = window_change(rows, "length", 0.4)  # the last 400 agent steps: 4 decisions fewer
    assert fit["rows"] == 5 and abs(fit["change"] + 4.0) < 1e-9 and abs(fit["mean"] - 92) < 1e-9
    with pytest.raises(ValueError, match="window must be a share of the run in \\(0, 1\\), got 1"):
        window_change(rows, "length", 1)

    def with_curve(result, slope):
        steps = list(range(0, 2001, 100))
        result["train"]["curve"] = {"agent_steps": steps, "stage": [1] * len(steps),
                                    "length": [60 + slope * a / 1000 for a in steps]}
        return result

    results = [with_curve(_fair_result(frame, seed, [40 + 30 * (frame != "world"), 42]),
                          -10.0 if frame == "world" else 0.0)
               for seed in range(3) for frame in ("world", "ego", "ego_forward")]
    cell = tables.marl_table(results)["fair"]["rows"]["push_block-coop-fixed"]["cells"]
    assert abs(cell["world"]["length_change"]["iqm"] + 8.0) < 1e-6  # 10 a 1,000 steps, over 800
    assert abs(cell["ego"]["length_change"]["iqm"]) < 1e-6
    (told,) = [f for f in findings.fair_marl_findings(tables.marl_table(results))["found"]
               if "training episode length still changed" in f]
    assert "so the world-centric teams were still getting faster" in told


def test_an_ablation_below_the_seeds_a_comparison_needs_is_not_compared():
    from hevbook.experiments import tables

    results = [_fair_result(frame, seed, [40, 42]) for seed in range(3)
               for frame in ("world", "ego", "ego_forward")]
    results += [_fair_result("ego", seed, [90, 92], variant="half") for seed in range(2)]
    (told,) = findings.fair_marl_findings(tables.marl_table(results))["ablations"]
    assert "too few seeds of ego-centric grids of half the extent have finished" in told
    assert "seeds: 2 and 3, of the 3" in told and "later" not in told


def test_an_ablation_whose_teams_never_finish_is_told_as_timeouts_not_as_later():
    from hevbook.experiments import tables

    results = [_fair_result(frame, seed, [40, 42]) for seed in range(3)
               for frame in ("world", "ego", "ego_forward")]
    results += [_fair_result("world", seed, [150, 150], variant="turn", success=False)
                for seed in range(3)]
    # half the extent: later, and fewer episodes finished (one of each seed's two)
    results += [_fair_result("ego", seed, [90, 150], variant="half", success=[True, False])
                for seed in range(3)]
    table = tables.marl_table(results)
    assert table["fair"]["rows"]["push_block-coop-fixed"]["cells"]["world-turn"]["success"][
        "high"] == 0
    half, turn = sorted(findings.fair_marl_findings(table)["ablations"])
    assert "turning controller did not finish one evaluation episode" in turn
    assert "150-decision limit" in turn and "later" not in turn
    assert "half the extent finish later than ego-centric teams" in half
    assert "they also finish fewer of their episodes (success" in half
