"""What the grids cost: measured per-step costs of each kind of run on this project's 2-core
machine (one thread a run), the estimates built on them, and the budgets the grids must fit.

Only meaningful for the CPU profiles; ``hevbook experiment KIND --cost`` prints
:func:`grid_cost`.
"""

from __future__ import annotations

import dataclasses

from .grid import (_preset_options, fair_marl_grid, grounded_grid, loop_grid, marl_grid,
                   perception_grid)
from .run_specs import MarlRun, PerceptionRun

#: costs used by :func:`grid_cost`, measured on this project's 2-core machine with one thread a
#: run, wall-clock seconds. Per perception step (batch 8, CNN, 120 x 56; Push Block 945 s and
#: Planar Construction 1,347 s for 3,000 steps of the grid's own runs, two at a time; Dungeon
#: Escape taken as Push Block), per closed-loop decision (rendering and one HEV-CVT inference;
#: an estimate), per recorded sample (Planar Construction, six cameras: 0.015 s beside two other
#: jobs; Push Block tiny 0.0034). Per 1,000 MARL agent steps, after the compiled grid kernels and
#: the leaner MA-POCA update (2026-12-18): the grid's seed-0 world-frame config of each env
#: trained for 65,536 agent steps, two runs at a time on the idle machine, the first update left
#: out (Push Block ``tiny`` 0.63, its ego frame 0.65; Dungeon Escape ``book`` 1.00; Planar
#: Construction ``book`` 1.10; before them the grid's own runs took 0.94, 1.21 and 1.24). Push
#: Block ``coop`` (three agents; the fair Table 3) has its own: 0.51, the learner's seconds of
#: the fair grid's first nine runs, arena fixed, beside one other run (2026-12-24: 16,199 s for
#: 31.7 M agent steps; their first three had run at 0.44, and a probe beside one to three other
#: runs at 0.76).
#: Recording and closed-loop costs count every episode to its limit: an upper bound.
#: A sample recorded with visibility and occlusion costs ``visibility_record_sample_s``: the
#: grid's own recording of ``push_block-fixed-short`` took 777 s for its 20,000 samples and 142 s
#: for the 4,000 of its report set, one process beside one or two other runs (2026-12-24), where
#: 60 samples timed alone had given 0.036 s each with them and 0.016 without (2026-12-18).
#: The grounded grid's runs (short-episode datasets, shuffled, the east-west flip, a pose head,
#: bearing and range biases and the floor projection) cost ``grounded_step_s`` a step: each env's
#: finished 4,000-step runs' training wall time over their steps, one thread beside one or two
#: other runs (2026-12-18; Push Block fixed world seeds 0 and 1 and ego seed 0: 0.778, 0.927,
#: 0.774 s; Dungeon Escape fixed world seed 0: 0.604 s). Planar Construction's has not been
#: measured: Push Block's times the paper variant's ratio between them (0.449 / 0.315). The
#: paper variant and the true-pose ceiling in that grid are counted at the same cost (a step of
#: either measured within 2 % of a grounded one without the floor projection). Their scoring
#: costs ``score_sample_s`` a sample of the report set (and of the held-out colours): a forward
#: pass each, the model's maps computed once (Push Block fixed world seed 0: 284 s for 6,000
#: forward passes, before :class:`~hevbook.perception.train.Predictions` saved the pose pass).
_COST = {"perception_step_s": {"push_block": 0.315, "dungeon_escape": 0.315,
                               "planar_construction": 0.449},
         "grounded_step_s": {"push_block": 0.78, "dungeon_escape": 0.60,
                             "planar_construction": round(0.78 * 0.449 / 0.315, 2)},
         "score_sample_s": 0.047,
         "record_sample_s": 0.01, "visibility_record_sample_s": 0.038, "loop_decision_s": 0.02,
         "marl_kilostep_s": {"push_block": 0.63, "dungeon_escape": 1.00,
                             "planar_construction": 1.10, "push_block-coop": 0.51}}


def training_cost(run) -> float:
    """The estimated training seconds of one perception or MARL run (one thread, beside one
    other run on this project's 2-core machine), from the measured costs in ``_COST``.

    Args:
        run: a :class:`~hevbook.experiments.run_specs.PerceptionRun` or
            :class:`~hevbook.experiments.run_specs.MarlRun`.

    Returns:
        Seconds.

    Raises:
        ValueError: for another kind of run.
    """
    if isinstance(run, PerceptionRun):
        if run.report is not None:  # the grounded grid's (and the grounded loop's models)
            return run.steps * _COST["grounded_step_s"][run.dataset.env]
        return run.steps * _COST["perception_step_s"][run.dataset.env]
    if isinstance(run, MarlRun):
        per = _COST["marl_kilostep_s"]
        return run.steps / 1000 * per.get(f"{run.env}-{run.preset}", per[run.env])
    raise ValueError(f"training_cost needs a PerceptionRun or a MarlRun, got {run!r}")


def scoring_cost(run: PerceptionRun) -> float:
    """The estimated seconds of scoring a perception run on its report set and its held-out
    colours (a forward pass a sample, ``_COST["score_sample_s"]``); 0 for a run without a report
    set (the first grid's, scored on its validation split during training).

    Args:
        run: a :class:`~hevbook.experiments.run_specs.PerceptionRun`.

    Returns:
        Seconds.

    Raises:
        ValueError: for another kind of run.
    """
    if not isinstance(run, PerceptionRun):
        raise ValueError(f"scoring_cost needs a PerceptionRun, got {run!r}")
    if run.report is None:
        return 0.0
    sets = [run.report] + ([run.heldout] if run.heldout is not None else [])
    return sum(d.episodes * d.decisions for d in sets) * _COST["score_sample_s"]


#: the CPU-hours the ``book`` grid was meant to fit in (on this project's 2-core machine).
BOOK_BUDGET_CPU_HOURS = 20.0
#: the CPU-hours the grounded grid's new runs may spend (training and recording).
GROUNDED_BUDGET_CPU_HOURS = 25.0
#: the CPU-hours the fair Table 3's runs may spend
#: (:func:`~hevbook.experiments.grid.fair_marl_grid`).
FAIR_BUDGET_CPU_HOURS = 25.0


def grid_cost(profile: str) -> dict:
    """A CPU-hours estimate of a profile's whole grid, from costs measured on this project's
    2-core machine (one thread a run); only meaningful for the CPU profiles.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        ``{"runs": {kind: n}, "cpu_hours": {part: hours}, "total_cpu_hours"}`` (``runs``'s
        ``perception`` counts both perception grids, ``grounded`` the second); the parts are
        ``perception`` (the first grid), ``grounded``
        (:func:`~hevbook.experiments.grid.grounded_grid`: training, scoring and its datasets'
        recording), ``loop`` (the closed loop on the paper variant's maps: its models and its
        play), ``loop_grounded`` (the same teams on the grounded models' maps: those models,
        their scoring and recordings, and the play; counted apart, as ``grounded`` is, being
        the grounded grid's), ``marl`` (the first Table 3), ``marl_fair``
        (:func:`~hevbook.experiments.grid.fair_marl_grid` at its nominal steps) and
        ``datasets`` (the first grid's recordings and the paper variant's loop datasets).
        ``runs`` also counts ``loop``, ``loop_grounded`` and ``marl_fair`` runs (``marl``
        counts both MARL grids). ``marl_fair_at_cap_cpu_hours`` is the fair
        grid's cost if every run went to its cap: the bound on it.
    """
    grounded = grounded_grid(profile)
    perception = perception_grid(profile)[:-len(grounded) or None]
    fair = fair_marl_grid(profile)
    marl = [r for r in marl_grid(profile) if r.row is None]
    loops = loop_grid(profile)
    loop_parts = {}
    for part, variant in (("loop", "paper"), ("loop_grounded", "grounded")):
        runs = [r for r in loops if r.variant == variant]
        models = {r.perception.id: r.perception for r in runs}
        # at most: every evaluation episode of the predicted variant (the one that renders)
        # played to the team's decision limit
        play = sum(r.episodes * _episode_limit(r.team.env, r.team.preset)
                   for r in runs) * _COST["loop_decision_s"]
        loop_parts[part] = (runs, models, sum(training_cost(m) + scoring_cost(m)
                                              for m in models.values()) + play)

    def recording(specs):
        return sum(d.episodes * d.decisions * (_COST["visibility_record_sample_s"]
                                               if d.visibility else _COST["record_sample_s"])
                   for d in specs)

    paper_models = loop_parts["loop"][1].values()
    grounded_models = loop_parts["loop_grounded"][1].values()
    grounded_sets = {d.name: d for r in grounded for d in (r.dataset, r.report, r.heldout)
                     if d is not None}
    # the first grid's recordings: the datasets its runs train and score on
    first_sets = {d.name: d for r in perception for d in (r.dataset, r.heldout) if d is not None}
    record = recording(list(first_sets.values()) + [m.dataset for m in paper_models])
    hours = {"perception": sum(map(training_cost, perception)) / 3600,
             "grounded": (sum(training_cost(r) + scoring_cost(r) for r in grounded)
                          + recording(grounded_sets.values())) / 3600,
             "loop": loop_parts["loop"][2] / 3600,
             "loop_grounded": (loop_parts["loop_grounded"][2] + recording(
                 [d for m in grounded_models for d in (m.dataset, m.report)])) / 3600,
             "marl": sum(map(training_cost, marl)) / 3600,
             "marl_fair": sum(map(training_cost, fair)) / 3600,
             "datasets": record / 3600}
    at_cap = sum(training_cost(dataclasses.replace(r, steps=r.cap)) for r in fair) / 3600
    return {"runs": {"perception": len(perception) + len(grounded), "grounded": len(grounded),
                     "marl": len(marl) + len(fair), "marl_fair": len(fair), "loop": len(loops),
                     "loop_grounded": len(loop_parts["loop_grounded"][0])},
            "cpu_hours": hours, "total_cpu_hours": sum(hours.values()),
            "marl_fair_at_cap_cpu_hours": at_cap}


def _episode_limit(env: str, preset: str | None) -> int:
    """The decision limit of an env on a preset (the preset's ``max_steps``, else the env's)."""
    from ..envs import ENVS

    options = _preset_options(env, preset)
    return int(options.get("max_steps", ENVS[env].OPTIONS["max_steps"].default))
