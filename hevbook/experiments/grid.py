"""The grids of independent runs behind the paper's two tables, one per profile.

A grid is a plain, ordered list of runs. Each run is a frozen dataclass with an ``id`` (also its
place under ``results/``), so a scheduler outside hevbook can be handed one command per run
(``hevbook experiment marl --list``) and any finished run can be summarised from any machine.

=================  ==========================================================================
grid               what it holds
=================  ==========================================================================
perception         HEV-CVT trained on one recorded dataset per env (Push Block twice: arena
                   fixed, the paper's setting, and rotated at each reset), for each target
                   frame (world, ego, ego_forward) and seed; Planar Construction is also
                   validated on wall and floor colours of hues never seen in training
marl               MA-POCA teams for each env, frame and seed on a preset of the task that
                   the profile's budget can learn; Push Block also trains world-frame teams
                   with the arena fixed
loop               the world-frame teams of ``marl`` acting on HEV-CVT's predicted map, beside
                   the same teams on the ground-truth grid; the model is trained on scenes of
                   the teams' own preset
=================  ==========================================================================

Order: Push Block first, both tables, then Dungeon Escape, then Planar Construction; within an
env, seed 0 of every cell before seed 1, so the first finished part already compares frames.

The ``book`` grid is sized for a 2-core machine (:func:`grid_cost` estimates it); ``paper``
runs the same commands at the paper's scale (EfficientNet-B4, 480 x 224, 2,000-episode
datasets; the full tasks at 15 M and 20 M agent steps) on a GPU; ``ci`` is a few seconds a run,
for the tests.
"""

from __future__ import annotations

import fnmatch
from dataclasses import asdict, dataclass, field

FRAMES = ("world", "ego", "ego_forward")
ENV_ORDER = ("push_block", "dungeon_escape", "planar_construction")
KINDS = ("perception", "marl", "loop")


@dataclass(frozen=True)
class DatasetSpec:
    """A perception dataset a grid records once and all its runs share.

    Attributes:
        name: its directory name under the work directory's ``data/``.
        env: the env.
        options: env options (``make_env`` keywords) of the recording.
        episodes: episodes recorded.
        max_steps: decisions per episode (short episodes give more varied scenes).
        seed: episode ``e`` is reset with ``seed + e``.
        image_size: ``(width, height)`` of the camera images.
    """

    name: str
    env: str
    options: dict
    episodes: int
    max_steps: int
    seed: int
    image_size: tuple

    def record_options(self) -> dict:
        """The env options of the recording, ``max_steps`` included."""
        return {**self.options, "max_steps": self.max_steps}


@dataclass(frozen=True)
class PerceptionRun:
    """One HEV-CVT training run of a grid: a dataset, a target frame, a seed.

    Attributes:
        profile: the grid's profile.
        dataset: the training dataset (10 % of its episodes held out for validation).
        target: the frame of the predicted map.
        seed: initialisation, split and order seed.
        steps: optimiser steps.
        batch_size: samples per step.
        backbone: ``"cnn"`` or an EfficientNet name.
        heldout: a second validation dataset (never trained on), or ``None``.
    """

    profile: str
    dataset: DatasetSpec
    target: str
    seed: int
    steps: int
    batch_size: int = 8
    backbone: str = "cnn"
    heldout: DatasetSpec | None = None
    kind: str = field(default="perception", init=False)

    @property
    def id(self) -> str:
        return f"perception/{self.dataset.name}/{self.target}/seed{self.seed}"

    @property
    def env(self) -> str:
        return self.dataset.env

    def to_dict(self) -> dict:
        """The run as plain data (what its result file records), with its ``id``."""
        return dict(asdict(self), id=self.id)


@dataclass(frozen=True)
class MarlRun:
    """One MA-POCA training run of a grid: an env (on a preset), a frame, a seed.

    Attributes:
        profile: the grid's profile.
        env: the env.
        frame: the frame of the agents' grid observations.
        seed: the run's seed.
        steps: agent steps of training.
        preset: the env preset trained and evaluated on (``None``: the paper's task).
        arena: ``"rotated"`` (the env's default, a random goal side), ``"fixed"``, or
            ``"none"`` for an env without the option (Planar Construction's stadium).
        eval_episodes: evaluation episodes (seeds from ``hevbook.marl.evaluate.EVAL_SEED``).
        settings: :class:`~hevbook.marl.poca.POCAConfig` fields that differ from the stock
            values, as ``(name, value)`` pairs (:data:`MARL_SETTINGS`).
    """

    profile: str
    env: str
    frame: str
    seed: int
    steps: int
    preset: str | None
    arena: str = "rotated"
    eval_episodes: int = 100
    settings: tuple = ()
    kind: str = field(default="marl", init=False)

    @property
    def cell(self) -> str:
        """The env, with ``-fixed`` for a fixed arena (the row of Table 3)."""
        return self.env + ("-fixed" if self.arena == "fixed" else "")

    @property
    def id(self) -> str:
        return f"marl/{self.cell}/{self.frame}/seed{self.seed}"

    def env_options(self) -> dict:
        """The env options beside the preset: ``rotate_arena=False`` for a fixed arena."""
        return {"rotate_arena": False} if self.arena == "fixed" else {}

    def to_dict(self) -> dict:
        """The run as plain data (what its result file records), with its ``id``."""
        return dict(asdict(self), id=self.id)


@dataclass(frozen=True)
class LoopRun:
    """One closed-loop evaluation: a trained world-frame team on a predicted map.

    Attributes:
        profile: the grid's profile.
        team: the :class:`MarlRun` whose team plays (world frame).
        perception: the :class:`PerceptionRun` whose model predicts the map (world target, on
            scenes of the team's preset).
        episodes: evaluation episodes per variant (the same seeds for every variant).
    """

    profile: str
    team: MarlRun
    perception: PerceptionRun
    episodes: int = 100
    kind: str = field(default="loop", init=False)

    @property
    def id(self) -> str:
        return f"loop/{self.team.cell}/seed{self.team.seed}"

    @property
    def env(self) -> str:
        return self.team.env

    @property
    def seed(self) -> int:
        return self.team.seed

    def to_dict(self) -> dict:
        """The run as plain data (what its result file records), with its ``id``."""
        return dict(asdict(self), id=self.id)


# -- the grids ----------------------------------------------------------------------------------

#: per profile: image size, dataset episodes and decisions, perception steps, backbone,
#: perception seeds, MARL seeds, evaluation episodes.
_SCALE = {
    "ci": dict(image=(120, 56), episodes=2, decisions=12, steps=4, backbone="cnn",
               perception_seeds=(0,), marl_seeds=(0, 1), eval_episodes=2, loop_episodes=2,
               loop_dataset_episodes={"push_block": 2, "dungeon_escape": 2,
                                      "planar_construction": 2}),
    "book": dict(image=(120, 56), episodes=250, decisions=80, steps=3000, backbone="cnn",
                 perception_seeds=(0, 1, 2), marl_seeds=(0, 1, 2, 3, 4), eval_episodes=100,
                 loop_episodes=50,
                 loop_dataset_episodes={"push_block": 1500, "dungeon_escape": 250,
                                        "planar_construction": 250}),
    "paper": dict(image=(480, 224), episodes=2000, decisions=80, steps=100_000,
                  backbone="efficientnet-b4", perception_seeds=(0, 1, 2),
                  marl_seeds=(0, 1, 2, 3, 4), eval_episodes=100, loop_episodes=100,
                  loop_dataset_episodes={"push_block": 2000, "dungeon_escape": 2000,
                                         "planar_construction": 2000}),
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

#: first episode seed of each dataset (far from the chapters' seeds and from each other).
_DATASET_SEEDS = {"push_block-fixed": 10_000, "push_block-rotated": 20_000,
                  "dungeon_escape": 30_000, "planar_construction": 40_000,
                  "planar_construction-heldout-colours": 50_000, "loop": 60_000}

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
        Name -> :class:`DatasetSpec`.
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
    return {name: DatasetSpec(name, env, options, episodes, s["decisions"],
                              _DATASET_SEEDS[name], tuple(s["image"]))
            for name, env, options, episodes in specs}


def perception_grid(profile: str) -> list[PerceptionRun]:
    """The perception runs of a profile, in the order they should run.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`PerceptionRun`.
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
    return runs


def marl_grid(profile: str) -> list[MarlRun]:
    """The MARL runs of a profile, in the order they should run.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`MarlRun`.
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

#: env options that change rewards or limits only, not what a camera sees: left out of the
#: closed loop's scene datasets.
_REWARD_OPTIONS = ("max_steps", "shaping")


def loop_grid(profile: str) -> list[LoopRun]:
    """The closed-loop runs of a profile: every world-frame team of the MARL grid (rotated
    arena) of the envs in :data:`LOOP_ENVS`, each with the one model trained on its preset's
    scenes.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        A list of :class:`LoopRun`.
    """
    _check_profile(profile)
    s = _SCALE[profile]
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
        for team in marl_grid(profile):
            if team.env == env and team.frame == "world" and team.arena != "fixed":
                runs.append(LoopRun(profile, team, model, s["loop_episodes"]))
    return runs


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
        The :class:`PerceptionRun` or :class:`MarlRun`.

    Raises:
        ValueError: no run has it.
    """
    for run in grid(kind, profile):
        if run.id == run_id:
            return run
    ids = [r.id for r in grid(kind, profile)]
    raise ValueError(f"no run {run_id!r} in the {profile} {kind} grid; allowed: {ids[0]!r} "
                     f".. {ids[-1]!r} ({len(ids)} runs; --list prints them)")


#: costs used by :func:`grid_cost`, measured on this project's 2-core machine with one thread a
#: run, wall-clock seconds. Per perception step (batch 8, CNN, 120 x 56; Push Block 945 s and
#: Planar Construction 1,347 s for 3,000 steps of the grid's own runs, two at a time; Dungeon
#: Escape taken as Push Block), per closed-loop decision (rendering and one HEV-CVT inference;
#: an estimate), per recorded sample (Planar Construction, six cameras: 0.015 s beside two other
#: jobs; Push Block tiny 0.0034). Per 1,000 MARL agent steps, after the compiled grid kernels and
#: the leaner MA-POCA update (2026-12-18): the grid's seed-0 world-frame config of each env
#: trained for 65,536 agent steps, two runs at a time on the idle machine, the first update left
#: out (Push Block ``tiny`` 0.63, its ego frame 0.65; Dungeon Escape ``book`` 1.00; Planar
#: Construction ``book`` 1.10; before them the grid's own runs took 0.94, 1.21 and 1.24).
#: Recording and closed-loop costs count every episode to its limit: an upper bound.
_COST = {"perception_step_s": {"push_block": 0.315, "dungeon_escape": 0.315,
                               "planar_construction": 0.449},
         "record_sample_s": 0.01, "loop_decision_s": 0.02,
         "marl_kilostep_s": {"push_block": 0.63, "dungeon_escape": 1.00,
                             "planar_construction": 1.10}}


def training_cost(run) -> float:
    """The estimated training seconds of one perception or MARL run (one thread, beside one
    other run on this project's 2-core machine), from the measured costs in ``_COST``.

    Args:
        run: a :class:`PerceptionRun` or :class:`MarlRun`.

    Returns:
        Seconds.

    Raises:
        ValueError: for another kind of run.
    """
    if isinstance(run, PerceptionRun):
        return run.steps * _COST["perception_step_s"][run.dataset.env]
    if isinstance(run, MarlRun):
        return run.steps / 1000 * _COST["marl_kilostep_s"][run.env]
    raise ValueError(f"training_cost needs a PerceptionRun or a MarlRun, got {run!r}")


#: the CPU-hours the ``book`` grid was meant to fit in (on this project's 2-core machine).
BOOK_BUDGET_CPU_HOURS = 20.0


def grid_cost(profile: str) -> dict:
    """A CPU-hours estimate of a profile's whole grid, from costs measured on this project's
    2-core machine (one thread a run); only meaningful for the CPU profiles.

    Args:
        profile: ``"ci"``, ``"book"`` or ``"paper"``.

    Returns:
        ``{"runs": {kind: n}, "cpu_hours": {part: hours}, "total_cpu_hours"}``.
    """
    perception = perception_grid(profile)
    marl = marl_grid(profile)
    models = {r.perception.id: r.perception for r in loop_grid(profile)}
    record = sum(d.episodes * d.max_steps for d in datasets(profile).values())
    record += sum(m.dataset.episodes * m.dataset.max_steps for m in models.values())
    # at most: every evaluation episode of the predicted variant (the one that renders) played
    # to the preset's limit
    loop = sum(r.episodes * r.perception.dataset.max_steps
               for r in loop_grid(profile)) * _COST["loop_decision_s"]
    hours = {"perception": sum(map(training_cost, perception)) / 3600,
             "loop": (sum(map(training_cost, models.values())) + loop) / 3600,
             "marl": sum(map(training_cost, marl)) / 3600,
             "datasets": record * _COST["record_sample_s"] / 3600}
    return {"runs": {"perception": len(perception), "marl": len(marl)},
            "cpu_hours": hours, "total_cpu_hours": sum(hours.values())}
