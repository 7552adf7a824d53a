"""MA-POCA, part 3: a run directory's files, its checkpoints, config, policy and log, written
atomically and loaded with ``weights_only=True`` (:mod:`hevbook.marl.poca` gives the reading
order)."""

from __future__ import annotations

import csv
import io
import os

import torch

from ...data.format import write_atomic
from .config import POCAConfig, make_stage_env
from .networks import Actor, build_actor


# ------------------------------------------------------------------------------------------------
# Run directories: checkpoints, the config, the policy, the log
# ------------------------------------------------------------------------------------------------
CHECKPOINT = "checkpoint.pt"
#: the actor alone, written beside every checkpoint: all a trained team needs to play.
POLICY = "policy.pt"
CONFIG = "config.json"
#: the convergence rule of a run that trains until flat (``train_poca(convergence=...)``).
CONVERGENCE = "convergence.json"
LOG = "log.csv"
#: the commands that made a run, with their commits (written by ``hevbook train``).
COMMANDS = "commands.json"
#: the columns of ``log.csv``, one row per update.
LOG_FIELDS = ("update", "agent_steps", "env_steps", "episodes", "stage", "preset", "return",
              "length", "success", "delivered", "policy_loss", "value_loss", "baseline_loss",
              "entropy", "approx_kl", "clip_fraction", "lr", "beta", "epsilon",
              "agent_steps_per_s", "wall_s")


def save_checkpoint(path: str, state: dict) -> None:
    """Write a checkpoint (a dict of ``state_dict`` objects, tensors and numbers) atomically.

    Args:
        path: the file.
        state: what :func:`~hevbook.marl.poca.train.train_poca` keeps: ``actor``, ``critic``,
            ``optimizer``, counters.
    """
    write_atomic(path, lambda f: torch.save(state, f))


def load_run(run_dir: str) -> tuple[POCAConfig, dict]:
    """The config and latest checkpoint of a run directory.

    Args:
        run_dir: a directory written by :func:`~hevbook.marl.poca.train.train_poca`.

    Returns:
        ``(config, state)``; the state was loaded with ``weights_only=True``.

    Raises:
        FileNotFoundError: no config or checkpoint in ``run_dir``.
    """
    config_path, ckpt_path = os.path.join(run_dir, CONFIG), os.path.join(run_dir, CHECKPOINT)
    for p in (config_path, ckpt_path):
        if not os.path.exists(p):
            raise FileNotFoundError(f"{p} does not exist: {run_dir!r} is not an MA-POCA run "
                                    f"directory with a checkpoint")
    with open(config_path) as f:
        config = POCAConfig.from_json(f.read())
    state = torch.load(ckpt_path, weights_only=True)
    return config, state


def load_actor(run_dir: str) -> tuple[POCAConfig, Actor]:
    """The config and trained actor of a run: from ``policy.pt`` (the actor alone, what a
    shipped team needs) or else from ``checkpoint.pt``.

    Args:
        run_dir: a directory written by :func:`~hevbook.marl.poca.train.train_poca`, or a copy of
            its ``config.json`` and ``policy.pt``.

    Returns:
        ``(config, actor)``, the actor in eval mode.

    Raises:
        FileNotFoundError: no config, or neither file.
    """
    config_path = os.path.join(run_dir, CONFIG)
    if not os.path.exists(config_path):
        raise FileNotFoundError(f"{config_path} does not exist: {run_dir!r} is not an MA-POCA "
                                f"run directory")
    with open(config_path) as f:
        config = POCAConfig.from_json(f.read())
    for name in (POLICY, CHECKPOINT):
        path = os.path.join(run_dir, name)
        if os.path.exists(path):
            state = torch.load(path, weights_only=True)["actor"]
            break
    else:
        raise FileNotFoundError(f"{run_dir!r} has neither {POLICY} nor {CHECKPOINT}")
    actor = build_actor(config, make_stage_env(config, config.stages()[-1]))
    actor.load_state_dict(state)
    return config, actor.eval()

def read_log_rows(path: str, upto: int) -> list[dict]:
    """A run's log rows up to an update, typed (a resumed run goes on from its checkpoint's).

    Args:
        path: the run's ``log.csv``.
        upto: the last update to keep (rows logged after the checkpoint are dropped).

    Returns:
        The rows in order (none when there is no log yet).
    """
    if not os.path.exists(path):
        return []
    def typed(value: str):
        for kind in (int, float):
            try:
                return kind(value)
            except ValueError:
                pass
        return value

    with open(path, newline="") as f:
        rows = [{k: typed(v) for k, v in row.items()} for row in csv.DictReader(f)]
    return [row for row in rows if row["update"] <= upto]


def write_log_rows(path: str, rows: list[dict]) -> None:
    """Write a run's log rows (:data:`LOG_FIELDS`) atomically.

    Args:
        path: the run's ``log.csv``.
        rows: every row so far.
    """
    text = io.StringIO()
    writer = csv.DictWriter(text, LOG_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(path, lambda f: f.write(text.getvalue().encode()))
