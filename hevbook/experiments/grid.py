"""The grids of independent runs behind the paper's two tables, one per profile.

A grid is a plain, ordered list of runs. Each run is a frozen dataclass
(:mod:`~hevbook.experiments.run_specs`) with an ``id`` (also its place under ``results/``), so a
scheduler outside hevbook can be handed one command per run (``hevbook experiment marl
--list``) and any finished run can be summarised from any machine.

=================  ==========================================================================
grid               what it holds
=================  ==========================================================================
perception         HEV-CVT trained on one recorded dataset per env (Push Block twice: arena
                   fixed, the paper's setting, and rotated at each reset), for each target
                   frame (world, ego, ego_forward) and seed; Planar Construction is also
                   validated on wall and floor colours of hues never seen in training. Then
                   the grounded grid (:func:`grounded_grid`, Table 2 again): the model that
                   estimates its pose, on datasets of many short episodes (Dungeon Escape
                   also with the arena fixed), beside the paper's variant and the true-pose
                   ceiling, every run scored on a report dataset of fresh episodes by one rule
marl               MA-POCA teams for each env, frame and seed on a preset of the task that
                   the profile's budget can learn; Push Block also trains world-frame teams
                   with the arena fixed. Then the fair Table 3 (:func:`fair_marl_grid`):
                   every frame on the same arena, teams trained until their success is flat,
                   a preset that needs cooperation, and the information and controller
                   ablations
loop               the world-frame teams of ``marl`` acting on HEV-CVT's predicted map, beside
                   the same teams on the ground-truth grid; the model is trained on scenes of
                   the teams' own preset. Each team also acts on the maps of a grounded model
                   (``grounding="estimated"``, trained on many short episodes of that preset
                   and scored on a report set of it, as the grounded grid's runs are)
=================  ==========================================================================

Order: Push Block first, both tables, then Dungeon Escape, then Planar Construction; within an
env, seed 0 of every cell before seed 1, so the first finished part already compares frames.

The ``book`` grid is sized for a 2-core machine (:func:`hevbook.experiments.cost.grid_cost`
estimates it); ``paper``
runs the same commands at the paper's scale (EfficientNet-B4, 480 x 224, 2,000-episode
datasets; the full tasks at 15 M and 20 M agent steps) on a GPU; ``ci`` is a few seconds a run,
for the tests.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass

from .run_specs import ENV_ORDER, FRAMES, KINDS, DatasetSpec, LoopRun, MarlRun, PerceptionRun

# -- the grids ----------------------------------------------------------------------------------

#: per profile: image size, dataset episodes and decisions, perception steps, backbone,
#: perception seeds, MARL seeds, evaluation episodes; for the grounded grid
#: (:func:`perception_grid`) the short-episode datasets (``short_episodes`` of
#: ``short_decisions`` decisions each), their report datasets (``report_episodes``) and the
#: optimiser steps of its runs (``grounded_steps``).
_SCALE = {
    "ci": dict(image=(120, 56), episodes=2, decisions=12, steps=4, backbone="cnn",
               perception_seeds=(0,), marl_seeds=(0, 1), eval_episodes=2, loop_episodes=2,
               loop_dataset_episodes={"push_block": 2, "dungeon_escape": 2,
                                      "planar_construction": 2},
               short_episodes=4, short_decisions=3, report_episodes=4, grounded_steps=4),
    "book": dict(image=(120, 56), episodes=250, decisions=80, steps=3000, backbone="cnn",
                 perception_seeds=(0, 1, 2), marl_seeds=(0, 1, 2, 3, 4), eval_episodes=100,
                 loop_episodes=50,
                 loop_dataset_episodes={"push_block": 1500, "dungeon_escape": 250,
                                        "planar_construction": 250},
                 short_episodes=2000, short_decisions=10, report_episodes=400,
                 grounded_steps=4000),
    "paper": dict(image=(480, 224), episodes=2000, decisions=80, steps=100_000,
                  backbone="efficientnet-b4", perception_seeds=(0, 1, 2),
                  marl_seeds=(0, 1, 2, 3, 4), eval_episodes=100, loop_episodes=100,
                  loop_dataset_episodes={"push_block": 2000, "dungeon_escape": 2000,
                                         "planar_construction": 2000},
                  short_episodes=2000, short_decisions=10, report_episodes=400,
                  grounded_steps=100_000),
}

#: per profile and env: ``(preset, agent steps)`` of the MARL grid. The book presets are small
#: versions of each task (see each env's ``PRESETS``). Push Block ``tiny`` (one block a unit
#: from the goal, 50 decisions) is learnt within the budget (world frame, seed 0: a success rate
#: of 0.40 after 400 k agent steps with the minibatch below, 0.40 to 0.46 after 1 M). The other
#: two use their ``book`` presets, the paper's task made smaller and given a potential-based
#: progress reward: on Dungeon Escape ``slow_dragon`` a random team escapes in 5 % of episodes and
#: MA-POCA reached a success rate of 0.01 after 440 k agent steps (world frame, seed 0); on
#: Planar Construction ``stage0`` reached 0.05 after 400 k, and in ``small`` a random team places
#: a puck in about one episode of fifteen. The paper trains the full tasks for ML-Agents' stock
#: step counts (:ref:`design notes <design-ma-poca>`).
MARL_TASKS = {
    "ci": {"push_block": ("tiny", 2_048), "dungeon_escape": ("slow_dragon", 2_048),
           "planar_construction": ("stage0", 2_048)},
    "book": {"push_block": ("tiny", 1_000_000), "dungeon_escape": ("book", 800_000),
             "planar_construction": ("book", 500_000)},
    "paper": {"push_block": (None, 15_000_000), "dungeon_escape": (None, 20_000_000),
              "planar_construction": (None, 20_000_000)},
}

#: per profile: MA-POCA settings that differ from the stock ones
#: (:ref:`design notes <design-ma-poca>`). At
#: the book budget a minibatch of 256 takes four gradient steps where 1,024 takes one, for about
#: the same compute: on Push Block ``tiny`` (world frame, seed 0) it reached a success rate of
#: 0.35 after 280 k agent steps where the stock minibatch reached 0.17.
MARL_SETTINGS = {"ci": (("minibatch", 256),), "book": (("minibatch", 256),), "paper": ()}

#: per profile: the fair Table 3's MA-POCA settings (:func:`fair_marl_grid`): the first
#: grid's, and a learning-rate floor of a tenth of the initial rate (``lr_final``), so that a
#: run trained past its nominal steps until flat keeps learning at a constant rate.
FAIR_SETTINGS = {p: settings + (("lr_final", 3e-5),) for p, settings in MARL_SETTINGS.items()}
#: the fair Table 3's nominal agent steps and caps per env, book profile (:data:`FAIR_ROWS`).
#: Push Block ``coop`` after its warm-up (world frame, seed 0, arena fixed, shaping 0.5): the
#: warm-up reached the promotion's 0.8 after 691 k agent steps, and ``coop`` a training
#: success of 0.27 by 1.2 M. Planar Construction ``few_pucks`` (world frame, seed 0): no episode
#: finished and at most 0.06 pucks placed an episode in 283 k agent steps, so its row gets the
#: first grid's half-million steps.
FAIR_STEPS = {"push_block": 2_000_000, "dungeon_escape": 800_000, "planar_construction": 500_000}
#: the fair Table 3's caps per env, book profile: the most agent steps a run trains. Push
#: Block's was 4 M at first: there the first two world-centric teams and one ego-forward team
#: were all still climbing (a training success of 0.63 to 0.88, +0.10 to +0.19 over the last
#: 40 % of the run), while both ego-centric teams had reached 0.8 by 0.46 M and were done at
#: their nominal 2 M. A cap that stops only the slower frame compares it unfinished, so the cap
#: is 8 M, and a cell that still reaches it says so.
FAIR_CAPS = {"push_block": 8_000_000, "dungeon_escape": 2_000_000,
             "planar_construction": 1_000_000}

#: first episode seed of each dataset (far from the chapters' seeds and from each other). A
#: short-episode training set starts where the dataset of its row in the first grid did (Push
#: Block fixed at 10,000 as the lead's recording of it; Dungeon Escape with the arena fixed is
#: new, at 80,000); the report sets and the held-out colours lie apart from every other, at
#: 70,000 + 1,000 k (400 episodes each in the book and paper grids).
_DATASET_SEEDS = {"push_block-fixed": 10_000, "push_block-rotated": 20_000,
                  "dungeon_escape": 30_000, "planar_construction": 40_000,
                  "planar_construction-heldout-colours": 50_000, "loop": 60_000,
                  "push_block-fixed-short": 10_000, "push_block-rotated-short": 20_000,
                  "dungeon_escape-fixed-short": 80_000, "dungeon_escape-rotated-short": 30_000,
                  "planar_construction-short": 40_000,
                  "push_block-fixed-short-report": 70_000,
                  "push_block-rotated-short-report": 71_000,
                  "dungeon_escape-fixed-short-report": 72_000,
                  "dungeon_escape-rotated-short-report": 73_000,
                  "planar_construction-short-report": 74_000,
                  "planar_construction-heldout-colours-short": 75_000,
                  "loop-short": 90_000, "loop-short-report": 96_000,
                  "loop-fixed-short": 100_000, "loop-fixed-short-report": 106_000}
#: the spacing of the grounded closed loop's datasets between envs (:func:`loop_grid`): env
#: ``k`` of :data:`ENV_ORDER` records its training set from ``loop-short + 2,000 k`` (2,000
#: episodes at most) and its report set from ``loop-short-report + 1,000 k`` (400); the same
#: for the fixed arena's (``loop-fixed-short``).
_LOOP_SHORT_SPACING = {"loop-short": 2_000, "loop-short-report": 1_000,
                       "loop-fixed-short": 2_000, "loop-fixed-short-report": 1_000}

#: the short-episode training sets of the grounded grid: name -> (env, options), in grid order.
SHORT_DATASETS = {
    "push_block-fixed-short": ("push_block", {"rotate_arena": False}),
    "push_block-rotated-short": ("push_block", {"rotate_arena": True}),
    "dungeon_escape-fixed-short": ("dungeon_escape", {"rotate_arena": False}),
    "dungeon_escape-rotated-short": ("dungeon_escape", {"rotate_arena": True}),
    "planar_construction-short": ("planar_construction",
                                  {"randomize_colors": True, "color_hues": [0.0, 300.0]}),
}
#: the held-out-colours set of a short-episode training set (scored as its report is).
SHORT_HELDOUT = {"planar_construction-short": "planar_construction-heldout-colours-short"}
#: the seed of the split of every report dataset into its calibration and reported halves
#: (:func:`~hevbook.data.dataset.split_by_episode`, half the episodes each): one split for
#: every run, model and baseline alike.
REPORT_SPLIT_SEED = 0
#: the share of a report dataset's episodes in its reported half (the held-out side of
#: :func:`~hevbook.data.dataset.split_by_episode`; the calibration half is the rest).
REPORTED_FRACTION = 0.5

#: the geometric forms of the grounded runs (``HEVCVTConfig.geometry``): the bearing and range
#: biases in the attention and the floor projection into the head.
GROUNDED_GEOMETRY = ("bearing", "range", "ipm")
#: per profile: the training settings of the grounded grid (all its runs, the paper variant
#: and the true-pose ceiling beside the grounded model included, so they differ only in
#: grounding): shuffled across the whole dataset, each sample mirrored east-west with
#: probability 0.5 where :data:`FLIP_ENVS` allows it.
GROUNDED_SETTINGS = {p: (("sampler", "shuffle"), ("flip_east_west", 0.5))
                     for p in ("ci", "book", "paper")}
#: the envs whose scenes the east-west flip maps to scenes the env draws
#: (:mod:`hevbook.data.augment`): Push Block (fixed: the goal on the south wall; rotated:
#: another wall the env also draws) and Planar Construction's symmetric stadium, not Dungeon
#: Escape, whose portal lies in one corner (a mirrored dungeon has it in the other, a layout no
#: quarter turn gives).
FLIP_ENVS = ("push_block", "planar_construction")


def grounded_settings(profile: str, env: str) -> tuple:
    """The training settings of a grounded-grid run (:data:`GROUNDED_SETTINGS`), without the
    east-west flip on an env outside :data:`FLIP_ENVS`.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.
        env: the env.

    Returns:
        ``(name, value)`` pairs.
    """
    _check_profile(profile)
    return tuple((k, v) for k, v in GROUNDED_SETTINGS[profile]
                 if not (k == "flip_east_west" and env not in FLIP_ENVS))

#: Planar Construction's colour split: training hues and held-out hues, in degrees.
TRAIN_HUES = (0.0, 300.0)
HELDOUT_HUES = (300.0, 360.0)


def _check_profile(profile: str) -> None:
    if profile not in _SCALE:
        raise ValueError(f"unknown grid profile {profile!r}; allowed: {sorted(_SCALE)}")


def datasets(profile: str) -> dict[str, DatasetSpec]:
    """The perception datasets of a profile's grid, by name (training sets, then held-out).

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        Name -> :class:`~hevbook.experiments.run_specs.DatasetSpec`.
    """
    _check_profile(profile)
    s = _SCALE[profile]
    specs = [("push_block-fixed", "push_block", {"rotate_arena": False}, s["episodes"]),
             ("push_block-rotated", "push_block", {"rotate_arena": True}, s["episodes"]),
             ("dungeon_escape", "dungeon_escape", {}, s["episodes"]),
             ("planar_construction", "planar_construction",
              {"randomize_colors": True, "color_hues": list(TRAIN_HUES)}, s["episodes"]),
             ("planar_construction-heldout-colours", "planar_construction",
              {"randomize_colors": True, "color_hues": list(HELDOUT_HUES)},
              max(1, s["episodes"] // 10))]
    out = {name: DatasetSpec(name, env, options, episodes, s["decisions"],
                             _DATASET_SEEDS[name], tuple(s["image"]))
           for name, env, options, episodes in specs}
    # the grounded grid's: short episodes with visibility (occlusion on), each training set with
    # its report set, Planar Construction also with held-out colours of report size
    short = []
    for name, (env, options) in SHORT_DATASETS.items():
        short += [(name, env, options, s["short_episodes"]),
                  (name + "-report", env, options, s["report_episodes"])]
        if name in SHORT_HELDOUT:
            short.append((SHORT_HELDOUT[name], env, {**options, "color_hues": list(HELDOUT_HUES)},
                          s["report_episodes"]))
    out.update({name: DatasetSpec(name, env, dict(options), episodes, None,
                                  _DATASET_SEEDS[name], tuple(s["image"]),
                                  episode_steps=s["short_decisions"], visibility=True,
                                  occlusion=True)
                for name, env, options, episodes in short})
    return out


def perception_grid(profile: str) -> list[PerceptionRun]:
    """The perception runs of a profile, in the order they should run: the first grid (the
    paper's variant on the 80-decision datasets), then the grounded grid
    (:func:`grounded_grid`).

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`~hevbook.experiments.run_specs.PerceptionRun`.
    """
    _check_profile(profile)
    s = _SCALE[profile]
    d = datasets(profile)
    groups = [("push_block-fixed", "push_block-rotated"), ("dungeon_escape",),
              ("planar_construction",)]
    runs = []
    for names in groups:
        for seed in s["perception_seeds"]:
            for name in names:
                heldout = d.get(f"{name}-heldout-colours")
                for target in FRAMES:
                    runs.append(PerceptionRun(profile, d[name], target, seed, s["steps"],
                                              backbone=s["backbone"], heldout=heldout))
    return runs + grounded_grid(profile)


#: the ablations beside the grounded model, trained on Push Block with the arena fixed in the
#: world frame: the paper's variant (no pose) and the true-pose ceiling.
GROUNDING_ABLATIONS = ("none", "true")
#: the cells of the grounded grid that get every seed of the profile, as (dataset, target);
#: every other cell gets the first seed. Table 2's comparison in the paper's setting (the arena
#: fixed) turns on these: all three frames of Push Block, so that its frame claim is decided over
#: every frame with the seeds a verdict takes, and the world frame of Dungeon Escape, so that its
#: model is weighed against the map prior. Planar Construction's world frame has one seed: at
#: seed 0 its pose head did not place the agents (a median error of 17 m), and two more seeds of
#: a model that does not localise would take about 2.7 CPU-hours to say little more. Every seed
#: of every cell would cost about 47 CPU-hours of training and scoring by the measured costs
#: (:mod:`hevbook.experiments.cost`); the grounded grids may spend 25
#: (:data:`~hevbook.experiments.cost.GROUNDED_BUDGET_CPU_HOURS`).
GROUNDED_EVERY_SEED = (("push_block-fixed-short", "world"), ("push_block-fixed-short", "ego"),
                       ("push_block-fixed-short", "ego_forward"),
                       ("dungeon_escape-fixed-short", "world"))
#: per profile: the cells of the grounded grid left out, as (dataset, target). The book grid
#: leaves out two cells that would have had one seed each, so no verdict: Dungeon Escape's
#: rotated arena (Push Block's rotated row is the harder setting the grounded model is tried
#: in, and the paper's variant has Dungeon Escape's rotated row, with every frame and seed) and
#: Planar Construction's ego_forward frame (its ego frame stands for the ego frames there). With
#: their datasets, about 2.5 CPU-hours by the measured costs, which the budget no longer had
#: once every Push Block frame got its seeds.
GROUNDED_LEFT_OUT = {"ci": (),
                     "book": (("dungeon_escape-rotated-short", "world"),
                              ("planar_construction-short", "ego_forward")),
                     "paper": ()}


def grounded_grid(profile: str) -> list[PerceptionRun]:
    """The grounded grid (Table 2 again): HEV-CVT with an estimated pose
    (``grounding="estimated"``) on the short-episode datasets, each run reported on its report
    dataset, in an order whose first part answers the question.

    * Push Block with the arena fixed, seed 0: world and ego frames, the paper's variant and
      the true-pose ceiling (:data:`GROUNDING_ABLATIONS`, world frame), ego_forward; then
      seeds 1 and 2 of every frame;
    * Push Block rotated, world frame (the harder row);
    * Dungeon Escape fixed, seed 0 of every frame, rotated in the world frame, then the fixed
      world frame's seeds 1 and 2;
    * Planar Construction (also scored on held-out colours), seed 0 of every frame.

    The cells of :data:`GROUNDED_EVERY_SEED` get every seed of the profile, the others its
    first, and the cells of :data:`GROUNDED_LEFT_OUT` are left out, so that the grid fits its
    budget.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`~hevbook.experiments.run_specs.PerceptionRun`.
    """
    _check_profile(profile)
    s = _SCALE[profile]
    d = datasets(profile)

    def run(name, target, seed, grounding="estimated"):
        spec = d[name]
        return PerceptionRun(profile, spec, target, seed, s["grounded_steps"],
                             backbone=s["backbone"],
                             heldout=d[SHORT_HELDOUT[name]] if name in SHORT_HELDOUT else None,
                             grounding=grounding,
                             geometry=GROUNDED_GEOMETRY if grounding != "none" else (),
                             report=d[name + "-report"],
                             settings=grounded_settings(profile, spec.env))

    first, *more = s["perception_seeds"]
    fixed = "push_block-fixed-short"
    runs = [run(fixed, "world", first), run(fixed, "ego", first)]
    runs += [run(fixed, "world", first, g) for g in GROUNDING_ABLATIONS]
    runs.append(run(fixed, "ego_forward", first))
    runs += [run(fixed, target, seed) for seed in more for target in FRAMES]
    runs.append(run("push_block-rotated-short", "world", first))
    for name, rotated in (("dungeon_escape-fixed-short", "dungeon_escape-rotated-short"),
                          ("planar_construction-short", None)):
        runs += [run(name, target, first) for target in FRAMES]
        if rotated is not None:
            runs.append(run(rotated, "world", first))
        if (name, "world") in GROUNDED_EVERY_SEED:
            runs += [run(name, "world", seed) for seed in more]
    every = [(r.dataset.name, r.target) for r in runs if r.seed != first]
    assert set(every) <= set(GROUNDED_EVERY_SEED), every  # the order above keeps the rule
    left_out = set(GROUNDED_LEFT_OUT[profile])
    return [r for r in runs if (r.dataset.name, r.target) not in left_out]


def marl_grid(profile: str) -> list[MarlRun]:
    """The MARL runs of a profile, in the order they should run.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`~hevbook.experiments.run_specs.MarlRun`.
    """
    _check_profile(profile)
    s = _SCALE[profile]
    runs = []
    for env in ENV_ORDER:
        preset, steps = MARL_TASKS[profile][env]
        for seed in s["marl_seeds"]:
            cells = [(frame, "rotated") for frame in FRAMES]
            if env == "push_block":
                cells.append(("world", "fixed"))
            if env == "planar_construction":  # a stadium: nothing to rotate
                cells = [(frame, "none") for frame in FRAMES]
            for frame, arena in cells:
                runs.append(MarlRun(profile, env, frame, seed, steps, preset, arena,
                                    s["eval_episodes"], MARL_SETTINGS[profile]))
    return runs + fair_marl_grid(profile)


@dataclass(frozen=True)
class FairRow:
    """One row of the fair Table 3 (:data:`FAIR_ROWS`): every frame of it plays on the same
    arena, and each run trains for ``steps`` agent steps, then on at its schedule's final values
    until its training success is flat (:class:`~hevbook.marl.convergence.ConvergenceRule`) or
    ``cap``.

    Attributes:
        name: the row's name (the runs' ``row``).
        env: the env.
        preset: the preset trained and evaluated on.
        arena: ``"fixed"``, ``"rotated"`` or ``"none"`` (Planar Construction's stadium).
        steps: nominal agent steps.
        cap: the most agent steps a run trains.
        seeds: how many of the profile's MARL seeds the row gets.
        options: env options beside the preset, as ``(name, value)`` pairs.
        curriculum: presets trained on in order before ``preset``, its last stage
            (:class:`~hevbook.marl.poca.config.POCAConfig`'s ``curriculum``); ``()``: none.
    """

    name: str
    env: str
    preset: str | None
    arena: str
    steps: int
    cap: int
    seeds: int
    options: tuple = ()
    curriculum: tuple = ()


_KEY_CHANNEL = (("key_signal", "channel"),)
#: Push Block ``coop`` is learnt after a warm-up on its size-1 block alone, with the progress
#: reward: a random team never delivers its size-2 block, and in two probes without the warm-up
#: (world frame, seed 0, arena fixed) no team finished an episode in 0.83 M and 0.46 M agent steps
_COOP_SHAPING = (("shaping", 0.5),)
_COOP_WARMUP = ("coop_warmup",)
#: the fair Table 3's rows, per profile (:class:`FairRow`). The primary rows are in
#: the paper's setting (the arena fixed; Planar Construction's stadium has nothing to rotate),
#: with Dungeon Escape's has-key signal in a channel of its own in every frame
#: (``key_signal="channel"``) and Planar Construction on ``few_pucks``, whose episodes the
#: scripted team finishes. The rotated arena's robustness check is the first grid's rows,
#: every frame of Push Block ``tiny`` and of Dungeon Escape, trained for a fixed budget: a
#: rotated ``coop`` row, three seeds a frame, would cost 5.5 to 7.6 CPU-hours (the fixed row's
#: agent steps) where the fair table's budget had under 2 left after its primary rows and
#: ablations (design notes, "the rotated arena's check").
FAIR_ROWS = {
    "ci": (FairRow("push_block-coop-fixed", "push_block", "coop", "fixed", 2_048, 4_096, 2,
                   _COOP_SHAPING, _COOP_WARMUP),
           FairRow("dungeon_escape-fixed", "dungeon_escape", "slow_dragon", "fixed", 2_048,
                   4_096, 1, _KEY_CHANNEL)),
    "book": (FairRow("push_block-coop-fixed", "push_block", "coop", "fixed",
                     FAIR_STEPS["push_block"], FAIR_CAPS["push_block"], 5, _COOP_SHAPING,
                     _COOP_WARMUP),
             FairRow("dungeon_escape-fixed", "dungeon_escape", "book", "fixed",
                     FAIR_STEPS["dungeon_escape"], FAIR_CAPS["dungeon_escape"], 5, _KEY_CHANNEL),
             FairRow("planar_construction-few_pucks", "planar_construction", "few_pucks", "none",
                     FAIR_STEPS["planar_construction"], FAIR_CAPS["planar_construction"], 5)),
    "paper": (FairRow("push_block-fixed", "push_block", None, "fixed", 15_000_000, 30_000_000, 5),
              FairRow("dungeon_escape-fixed", "dungeon_escape", None, "fixed", 20_000_000,
                      40_000_000, 5, _KEY_CHANNEL),
              FairRow("planar_construction", "planar_construction", None, "none", 20_000_000,
                      40_000_000, 5)),
}
#: the ablations of the fair table's first row (:data:`ABLATION_ROW`): name -> (frame, env
#: options). ``half``: the ego grid's extent halved (``ego_extent=0.5``, the cells outside
#: blanked), so that the ego frame sees less than the world frame (the information claim);
#: ``turn``: world-frame grids with the ego frame's turning controller, and each agent's heading
#: as two channels (``heading_channels``), which that controller needs in a frame that does not
#: turn with the agent (a heading marker drawn in the grid was too faint to learn from, design
#: notes); ``compass``:
#: ego grids with the world frame's compass controller. The last two measure perception and
#: control apart.
ABLATIONS = {"half": ("ego", (("ego_extent", 0.5),)),
             "turn": ("world", (("controller", "turn"), ("heading_channels", True))),
             "compass": ("ego", (("controller", "compass"),))}
#: the row whose cells the ablations vary
ABLATION_ROW = "push_block-coop-fixed"
#: how many of that row's seeds each ablation gets (its first ones)
ABLATION_SEEDS = 3


def fair_marl_grid(profile: str) -> list[MarlRun]:
    """The fair Table 3's runs (:data:`FAIR_ROWS`, :data:`ABLATIONS`), in the order whose first
    part answers the question: the first row's three frames seed by seed, then its ablations
    (the first :data:`ABLATION_SEEDS` seeds each), then the other rows, each seed by seed. They
    train with :data:`FAIR_SETTINGS` (a learning-rate floor, so that the tail after the nominal
    steps still learns), and with the row's curriculum where it has one.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`~hevbook.experiments.run_specs.MarlRun`, each with its ``row`` and
        ``cap``.
    """
    _check_profile(profile)
    s = _SCALE[profile]
    runs = []
    for row in FAIR_ROWS[profile]:
        columns = [(frame, "", ()) for frame in FRAMES]
        if row.name == ABLATION_ROW:
            columns += [(frame, variant, extra) for variant, (frame, extra) in ABLATIONS.items()]
        seeds = s["marl_seeds"][:row.seeds]
        cells = [(seed, c) for seed in seeds for c in columns[:len(FRAMES)]]
        cells += [(seed, c) for c in columns[len(FRAMES):] for seed in seeds[:ABLATION_SEEDS]]
        settings = FAIR_SETTINGS[profile] + ((("curriculum", row.curriculum + (row.preset,)),)
                                             if row.curriculum else ())
        for seed, (frame, variant, extra) in cells:
            runs.append(MarlRun(profile, row.env, frame, seed, row.steps, row.preset, row.arena,
                                s["eval_episodes"], settings, row=row.name, variant=variant,
                                options=tuple(row.options) + tuple(extra), cap=row.cap))
    return runs


def _preset_options(env: str, preset: str | None) -> dict:
    from ..envs import ENVS

    return dict(ENVS[env].PRESETS[preset]) if preset is not None else {}


#: per profile: the envs whose world-frame teams the closed loop plays. The book grid leaves out
#: Planar Construction: its world-frame team finishes no episode at the book budget (seed 0:
#: success 0.00 and 0.17 pucks placed an episode in 100 evaluation episodes), so there is no
#: episode length or success to lose on a predicted map, and the 0.8 CPU-hour its loop would
#: take goes to the tables.
LOOP_ENVS = {"ci": ENV_ORDER, "book": ("push_block", "dungeon_escape"), "paper": ENV_ORDER}
#: per profile: which teams also play on a grounded model's maps, as ``(envs, team seeds with the
#: arena rotated, team seeds with the arena fixed)``; ``None`` for every seed. The book grid
#: plays Push Block only, since its target is Push Block's, and spends its seeds on the paper's
#: setting: the first three teams trained with the arena fixed (the fewest a verdict takes,
#: :data:`~hevbook.experiments.verdicts.MIN_SEEDS`), and the rotated arena's first team as a
#: look at the harder setting. Each team's loop trains its team again where the work directory
#: has lost it (about 0.2 to 0.3 CPU-hours a Push Block team), and each model is trained again
#: with its datasets (about 0.9): the four rotated seeds and Dungeon Escape's five with its
#: model would take about 4 CPU-hours that the grounded grid's budget
#: (:data:`~hevbook.experiments.cost.GROUNDED_BUDGET_CPU_HOURS`) does not have.
GROUNDED_LOOP = {"ci": (ENV_ORDER, None, None), "book": (("push_block",), 1, 3),
                 "paper": (ENV_ORDER, None, None)}

#: env options that change rewards or limits only, not what a camera sees: left out of the
#: closed loop's scene datasets.
_REWARD_OPTIONS = ("max_steps", "shaping")


def loop_grid(profile: str) -> list[LoopRun]:
    """The closed-loop runs of a profile: every world-frame team of the MARL grid (rotated
    arena) of the envs in :data:`LOOP_ENVS`, each with the one model trained on its preset's
    scenes, then again with the one grounded model of its env (``loop/ENV/grounded/seedK``);
    after them, the env's world-frame teams trained with the arena fixed (the paper's setting,
    Table 3's ``ENV-fixed`` row) on the maps of a grounded model of fixed-arena scenes
    (``loop/ENV-fixed/grounded/seedK``). The grounded loops play the envs and the first team
    seeds of :data:`GROUNDED_LOOP`.

    The grounded model (:data:`GROUNDED_GEOMETRY`, :func:`grounded_settings`, world target,
    seed 0) is trained on many short episodes of the team's own preset (the grounded grid's
    episodes and decisions, visibility and occlusion on, the same image size) and scored on a
    report set of that preset, as the grounded grid's runs are; its datasets' seeds lie apart
    from every other dataset's (``loop-short`` and ``loop-short-report`` of the seeds, a
    few thousand apart between envs; ``loop-fixed-short`` and its report for the fixed arena).

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`~hevbook.experiments.run_specs.LoopRun`.
    """
    _check_profile(profile)
    s = _SCALE[profile]
    grounded_envs, rotated_seeds, fixed_seeds = GROUNDED_LOOP[profile]
    runs = []
    for env in LOOP_ENVS[profile]:
        preset, _ = MARL_TASKS[profile][env]
        options = _preset_options(env, preset)
        name = f"{env}-{preset}" if preset else f"{env}-task"
        # episodes are cut at the preset's limit or the grid's decisions, whichever is shorter;
        # the scripted team ends Push Block tiny episodes early (about 12 decisions), so that
        # dataset holds more episodes for about as many scenes as the others
        dataset = DatasetSpec(name, env,
                              {k: v for k, v in options.items() if k not in _REWARD_OPTIONS},
                              s["loop_dataset_episodes"][env],
                              min(int(options.get("max_steps", s["decisions"])), s["decisions"]),
                              _DATASET_SEEDS["loop"] + 1000 * ENV_ORDER.index(env),
                              tuple(s["image"]))
        model = PerceptionRun(profile, dataset, "world", 0, s["steps"], backbone=s["backbone"])
        grounded = _loop_grounded_model(profile, env, name, options)
        # the paper's setting: teams trained with the arena fixed, on a grounded model of
        # fixed-arena scenes, after the rotated arena's runs
        fixed_model = _loop_grounded_model(profile, env, name,
                                           {**options, "rotate_arena": False}, fixed=True)
        fixed = []
        teams = [t for t in marl_grid(profile)
                 if t.env == env and t.frame == "world" and t.row is None]
        for team in teams:
            if team.arena != "fixed":
                runs.append(LoopRun(profile, team, model, s["loop_episodes"]))
                if env in grounded_envs and _among_first(team.seed, rotated_seeds, profile):
                    runs.append(LoopRun(profile, team, grounded, s["loop_episodes"]))
            elif env in grounded_envs and _among_first(team.seed, fixed_seeds, profile):
                fixed.append(LoopRun(profile, team, fixed_model, s["loop_episodes"]))
        runs += fixed
    return runs


def _among_first(seed: int, count: int | None, profile: str) -> bool:
    """Whether a team seed is among a profile's first ``count`` MARL seeds (every seed for
    ``None``)."""
    seeds = _SCALE[profile]["marl_seeds"]
    return count is None or seed in seeds[:count]


def _loop_grounded_model(profile: str, env: str, name: str, options: dict,
                         fixed: bool = False) -> PerceptionRun:
    """The grounded model of an env's closed loop (:func:`loop_grid`): ``name`` names the
    team's preset, ``options`` are its env options; ``fixed`` for the teams trained with the
    arena fixed (datasets ``NAME-fixed-short`` and its report, seeds of their own)."""
    s = _SCALE[profile]
    k = ENV_ORDER.index(env)
    scene = {key: v for key, v in options.items() if key not in _REWARD_OPTIONS}
    # the preset's own decision limit where it has one (episode_steps of each episode recorded)
    limit = int(options["max_steps"]) if "max_steps" in options else None
    arena = "-fixed" if fixed else ""

    def spec(suffix, episodes):
        seed_name = "loop" + arena + suffix
        return DatasetSpec(f"{name}{arena}{suffix}", env, dict(scene), episodes, limit,
                           _DATASET_SEEDS[seed_name] + _LOOP_SHORT_SPACING[seed_name] * k,
                           tuple(s["image"]), episode_steps=s["short_decisions"],
                           visibility=True, occlusion=True)

    return PerceptionRun(profile, spec("-short", s["short_episodes"]), "world", 0,
                         s["grounded_steps"], backbone=s["backbone"], grounding="estimated",
                         geometry=GROUNDED_GEOMETRY,
                         report=spec("-short-report", s["report_episodes"]),
                         settings=grounded_settings(profile, env))


def grid(kind: str, profile: str, only: str | None = None) -> list:
    """The runs of one kind of grid, optionally those whose id matches a glob.

    Args:
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.
        profile: ``"ci"``, ``"book"`` or ``"paper"``.
        only: a glob on run ids (``"marl/push_block/*"``), or ``None`` for all.

    Returns:
        The runs, in grid order.

    Raises:
        ValueError: an unknown kind or profile, or a glob that matches no run.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown experiment {kind!r}; allowed: {list(KINDS)}")
    runs = {"perception": perception_grid, "marl": marl_grid, "loop": loop_grid}[kind](profile)
    if only is not None:
        picked = [r for r in runs if fnmatch.fnmatchcase(r.id, only)]
        if not picked:
            raise ValueError(f"--only {only!r} matches no run of the {profile} {kind} grid; "
                             f"ids look like {runs[0].id!r}")
        runs = picked
    return runs


def find_run(kind: str, profile: str, run_id: str):
    """The run of a grid with this id.

    Args:
        kind: ``"perception"``, ``"marl"`` or ``"loop"``.
        profile: ``"ci"``, ``"book"`` or ``"paper"``.
        run_id: the run's ``id``, e.g. ``"marl/push_block/world/seed0"``.

    Returns:
        The :class:`~hevbook.experiments.run_specs.PerceptionRun`,
        :class:`~hevbook.experiments.run_specs.MarlRun` or
        :class:`~hevbook.experiments.run_specs.LoopRun`.

    Raises:
        ValueError: no run has it.
    """
    for run in grid(kind, profile):
        if run.id == run_id:
            return run
    ids = [r.id for r in grid(kind, profile)]
    raise ValueError(f"no run {run_id!r} in the {profile} {kind} grid; allowed: {ids[0]!r} "
                     f".. {ids[-1]!r} ({len(ids)} runs; --list prints them)")
