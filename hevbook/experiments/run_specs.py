"""The runs of the experiment grids, as frozen dataclasses: a perception run, a MARL run, a
closed-loop run and the dataset a perception run records, each with the ``id`` that is also its
place under ``results/``. The grids that list them per profile are in
:mod:`hevbook.experiments.grid`.
"""

from __future__ import annotations

import dataclasses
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
        max_steps: the env's decision limit of the recording, or ``None`` for the env's own
            (a recording of short episodes stops each one after ``episode_steps``).
        seed: episode ``e`` is reset with ``seed + e``.
        image_size: ``(width, height)`` of the camera images.
        episode_steps: record only the first so many decisions of each episode (many short
            episodes, layouts drawn afresh), or ``None`` for every decision.
        visibility: store each sample's per-cell visibility masks
            (:mod:`hevbook.data.visibility`).
        occlusion: with ``visibility``, a cell also needs a clear line of sight.

    Raises:
        ValueError: neither ``max_steps`` nor ``episode_steps`` bounds an episode, or
            ``occlusion`` without ``visibility``.
    """

    name: str
    env: str
    options: dict
    episodes: int
    max_steps: int | None
    seed: int
    image_size: tuple
    episode_steps: int | None = None
    visibility: bool = False
    occlusion: bool = False

    def __post_init__(self):
        if self.max_steps is None and self.episode_steps is None:
            raise ValueError(f"dataset {self.name!r}: max_steps=None (the env's own limit) needs "
                             f"episode_steps to bound what is recorded of an episode")
        if self.occlusion and not self.visibility:
            raise ValueError(f"dataset {self.name!r}: occlusion=True needs visibility=True")

    @property
    def decisions(self) -> int:
        """The most decisions recorded of an episode: ``episode_steps`` where set, else
        ``max_steps``."""
        return self.episode_steps if self.episode_steps is not None else self.max_steps

    def record_options(self) -> dict:
        """The env options of the recording, ``max_steps`` included where the spec sets it."""
        return {**self.options, **({} if self.max_steps is None
                                   else {"max_steps": self.max_steps})}

    def to_dict(self) -> dict:
        """The spec as plain data; the fields added for short episodes are left out while they
        hold their defaults, so a result stored before they existed still matches its run."""
        return _without_defaults(asdict(self), _DATASET_LATER_FIELDS)


#: :class:`DatasetSpec` fields added after results were stored, with their defaults.
_DATASET_LATER_FIELDS = {"episode_steps": None, "visibility": False, "occlusion": False}
#: :class:`PerceptionRun` fields added after results were stored, with their defaults.
_RUN_LATER_FIELDS = {"grounding": "none", "geometry": (), "report": None, "settings": ()}
#: the path segment of a run's id for each grounding (``""``: the paper's variant, whose ids
#: are those of the first grid).
GROUNDING_IDS = {"none": "", "estimated": "grounded/", "true": "true-pose/"}


def _without_defaults(values: dict, later: dict) -> dict:
    return {k: v for k, v in values.items() if not (k in later and v == later[k])}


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
        heldout: a second validation dataset (never trained on), or ``None``; for a run with a
            ``report`` dataset it is scored by the same rule as the report.
        grounding: :class:`~hevbook.perception.model.HEVCVTConfig`'s ``grounding``:
            ``"none"`` (the paper's variant), ``"estimated"`` (the pose head) or ``"true"``
            (the true-pose ceiling).
        geometry: the grounded attention's geometric forms (``HEVCVTConfig.geometry``), or
            ``()`` for the config's default.
        report: the dataset of fresh episodes the run is reported on (split by episode into a
            calibration half and a reported half, :data:`~hevbook.experiments.grid.REPORT_SPLIT_SEED`), or ``None``.
        settings: :class:`~hevbook.perception.train.PerceptionTrainConfig` fields that differ
            from the stock values, as ``(name, value)`` pairs.

    Raises:
        ValueError: an unknown grounding.
    """

    profile: str
    dataset: DatasetSpec
    target: str
    seed: int
    steps: int
    batch_size: int = 8
    backbone: str = "cnn"
    heldout: DatasetSpec | None = None
    grounding: str = "none"
    geometry: tuple = ()
    report: DatasetSpec | None = None
    settings: tuple = ()
    kind: str = field(default="perception", init=False)

    def __post_init__(self):
        if self.grounding not in GROUNDING_IDS:
            raise ValueError(f"unknown grounding {self.grounding!r}; allowed: "
                             f"{list(GROUNDING_IDS)}")

    @property
    def id(self) -> str:
        return (f"perception/{self.dataset.name}/{self.target}/"
                f"{GROUNDING_IDS[self.grounding]}seed{self.seed}")

    @property
    def env(self) -> str:
        return self.dataset.env

    @property
    def variant(self) -> str:
        """``"paper"``, ``"grounded"`` or ``"true-pose"``: the model's grounding, as the
        tables name it."""
        return {"none": "paper", "estimated": "grounded", "true": "true-pose"}[self.grounding]

    def fields(self) -> dict:
        """The run as plain data without its ``id``; the fields added for the grounded grid
        are left out while they hold their defaults (so are the datasets'), so a result stored
        before they existed still matches its run."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values = _without_defaults(values, _RUN_LATER_FIELDS)
        for key in ("dataset", "heldout", "report"):
            if values.get(key) is not None:
                values[key] = values[key].to_dict()
        return values

    def to_dict(self) -> dict:
        """The run as plain data (what its result file records), with its ``id``."""
        return dict(self.fields(), id=self.id)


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
        settings: :class:`~hevbook.marl.poca.config.POCAConfig` fields that differ from the stock
            values, as ``(name, value)`` pairs (:data:`~hevbook.experiments.grid.MARL_SETTINGS`).
        row: the Table 3 row the run belongs to, by name (the fair table's rows,
            :data:`~hevbook.experiments.grid.FAIR_ROWS`); ``None``: the first grid's, named by the env (``-fixed`` for a
            fixed arena).
        variant: an ablation of the frame's cell (:data:`~hevbook.experiments.grid.ABLATIONS`: ``"half"``, ``"turn"``,
            ``"compass"``), shown after the frame in the id; ``""``: the frame itself.
        options: env options beside the preset and the arena, as ``(name, value)`` pairs
            (the has-key channel, an ego extent, a controller).
        cap: with a cap, the run trains on past ``steps`` until its training success is flat
            by :class:`~hevbook.marl.convergence.ConvergenceRule` (its defaults), or until
            ``cap`` agent steps (:func:`~hevbook.marl.poca.train.train_poca`); ``None``: it stops at
            ``steps``.

    Raises:
        ValueError: a cap below ``steps``.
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
    row: str | None = None
    variant: str = ""
    options: tuple = ()
    cap: int | None = None
    kind: str = field(default="marl", init=False)

    def __post_init__(self):
        if self.cap is not None and self.cap < self.steps:
            raise ValueError(f"{self.id}: cap {self.cap} is below its {self.steps} steps; "
                             f"allowed: None or at least the steps")

    @property
    def cell(self) -> str:
        """The row of Table 3 (:func:`marl_row_name`)."""
        return marl_row_name(self.fields())

    @property
    def column(self) -> str:
        """The row's column the run counts in (:func:`marl_column_name`)."""
        return marl_column_name(self.fields())

    @property
    def id(self) -> str:
        fields = self.fields()
        return f"marl/{marl_row_name(fields)}/{marl_column_name(fields)}/seed{self.seed}"

    def env_options(self) -> dict:
        """The env options beside the preset: ``rotate_arena=False`` for a fixed arena, then
        the run's ``options``."""
        return {**({"rotate_arena": False} if self.arena == "fixed" else {}),
                **dict(self.options)}

    def fields(self) -> dict:
        """The run's fields as plain data, leaving out ``row``, ``variant``, ``options`` and
        ``cap`` where they keep their defaults (so the first grid's results still match)."""
        values = asdict(self)
        for name in _FAIR_FIELDS:
            if values[name] == getattr(MarlRun, name):
                del values[name]
        return values

    def to_dict(self) -> dict:
        """The run as plain data (what its result file records), with its ``id``."""
        return dict(self.fields(), id=self.id)


_FAIR_FIELDS = ("row", "variant", "options", "cap")


def marl_row_name(run: dict) -> str:
    """The Table 3 row of a MARL run given as plain data (a result's ``run``, or
    :meth:`MarlRun.fields`): its ``row``, else the env with ``-fixed`` for a fixed arena.

    Args:
        run: the run's fields (``env``, ``arena``, and ``row`` where it has one).
    """
    return run.get("row") or run["env"] + ("-fixed" if run["arena"] == "fixed" else "")


def marl_column_name(run: dict) -> str:
    """The column of its Table 3 row a MARL run counts in: its frame, with its ablation after
    a dash (``ego-half``).

    Args:
        run: the run's fields (``frame``, and ``variant`` where it has one).
    """
    return run["frame"] + (f"-{run['variant']}" if run.get("variant") else "")


@dataclass(frozen=True)
class LoopRun:
    """One closed-loop evaluation: a trained world-frame team on a predicted map.

    Attributes:
        profile: the grid's profile.
        team: the :class:`MarlRun` whose team plays (world frame).
        perception: the :class:`PerceptionRun` whose model predicts the map (world target, on
            scenes of the team's preset): the paper's variant, or a grounded model
            (``grounding="estimated"``, with a report dataset); never the true-pose ceiling,
            which would need the simulator's poses.
        episodes: evaluation episodes per variant (the same seeds for every variant).

    Raises:
        ValueError: a perception run of another target than the world, or one with
            ``grounding="true"``.
    """

    profile: str
    team: MarlRun
    perception: PerceptionRun
    episodes: int = 100
    kind: str = field(default="loop", init=False)

    def __post_init__(self):
        if self.perception.target != "world":
            raise ValueError(f"a closed-loop team acts on a world-centric map; its perception "
                             f"run {self.perception.id!r} predicts {self.perception.target!r}")
        if self.perception.grounding == "true":
            raise ValueError(f"the closed loop gives its model camera images only; "
                             f"{self.perception.id!r} has grounding='true' (it reads the "
                             f"recorded poses); allowed: 'none', 'estimated'")

    @property
    def id(self) -> str:
        """``loop/CELL/seedK``, with ``grounded/`` before the seed for a grounded model."""
        return (f"loop/{self.team.cell}/{GROUNDING_IDS[self.perception.grounding]}"
                f"seed{self.team.seed}")

    @property
    def variant(self) -> str:
        """The model's grounding as the tables name it: ``"paper"`` or ``"grounded"``."""
        return self.perception.variant

    @property
    def env(self) -> str:
        return self.team.env

    @property
    def seed(self) -> int:
        return self.team.seed

    def to_dict(self) -> dict:
        """The run as plain data (what its result file records), with its ``id``."""
        return dict(asdict(self), team=self.team.fields(), perception=self.perception.fields(),
                    id=self.id)
