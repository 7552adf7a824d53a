"""``hevbook bench train``: learner throughput of MA-POCA beside the SB3 PPO baseline.

Both trainers learn on the same env (Push Block's ``book`` preset, world frame by default) with
the same grid encoder (:class:`~hevbook.marl.networks.GridEncoder`, 256 wide), the same rollout
(32 env copies x 64 decisions), minibatch (1,024 agent steps), epochs (3) and cores: SB3 as one
process with two torch threads, MA-POCA as its learner with two torch threads and its collector
process (:class:`~hevbook.marl.poca.rollout.AsyncCollector`) with one, which plays the next
rollout while the learner updates and then waits (measured idle: 2,660 agent steps/s with two
learner threads against 2,180 with one).
A figure is agent steps per second of the whole learner: collecting the rollout and the updates,
from the first rollout on (building the networks and the first resets excluded). MA-POCA is
measured before and after SB3 and its slower figure kept, so a machine whose load changes during
the run does not flatter it. The target is the ratio: 1.5, with 1.2 the least acceptable.
"""

from __future__ import annotations

import os
import tempfile
import time

import torch

#: the ratio of MA-POCA's rate to SB3's to reach, and the least acceptable one (the floor).
TRAIN_TARGET, TRAIN_FLOOR = 1.5, 1.2


def measure_poca_throughput(config, agent_steps: int) -> dict:
    """Agent steps per second of MA-POCA learning for ``agent_steps`` (whole rollouts).

    Args:
        config: a :class:`~hevbook.marl.poca.config.POCAConfig`.
        agent_steps: how many agent steps to time (rounded up to whole rollouts; one rollout
            more is trained first and not timed).

    Returns:
        ``{"trainer", "threads", "processes", "agent_steps", "seconds",
        "agent_steps_per_s"}``.
    """
    from .poca import make_stage_env, train_poca

    threads_before = torch.get_num_threads()
    rows = []
    try:
        with tempfile.TemporaryDirectory() as out:
            # one rollout more than asked: the first update, which waits for the collector
            # process to start, is left out of the figure
            per_rollout = config.n_envs * config.horizon * len(
                make_stage_env(config, config.stages()[0]).possible_agents)
            train_poca(config, agent_steps + per_rollout, os.path.join(out, "run"),
                       progress=False, checkpoint_every=10**9, on_update=rows.append)
    finally:
        torch.set_num_threads(threads_before)
    steps = rows[-1]["agent_steps"] - rows[0]["agent_steps"]
    seconds = rows[-1]["wall_s"] - rows[0]["wall_s"]
    return {"trainer": "poca", "threads": config.threads,
            "processes": 2 if config.collector_process else 1, "agent_steps": int(steps),
            "seconds": seconds, "agent_steps_per_s": steps / seconds}


def bench_train(agent_steps: int | None = None, threads: int = 2, env: str = "push_block",
                frame: str = "world", preset: str = "book", progress: bool = True,
                n_envs: int = 32, horizon: int = 64, minibatch: int = 1024) -> dict:
    """MA-POCA and SB3 PPO throughput on the same env and sizes, measured in one run.

    Args:
        agent_steps: agent steps per measurement (default: three rollouts, 12,288 on the book
            preset).
        threads: cores for each trainer (2: both cores of the reference machine): SB3 gets
            that many torch threads; so does MA-POCA's learner, with, from 2 on, its collector
            process beside it (one thread).
        env: the env.
        frame: the frame.
        preset: the env preset.
        progress: print a line per measurement.
        n_envs: env copies of both trainers.
        horizon: decisions per copy per rollout.
        minibatch: agent steps per gradient step.

    Returns:
        ``{"benchmark", "machine", "settings", "rows", "ratio", "target", "floor",
        "load_average_before"}``.

    Raises:
        ValueError: fewer than one agent step or thread.
    """
    import hevbook

    from ..provenance import machine_info
    from .poca import POCAConfig
    from .ppo_sb3 import SB3PPOConfig

    if threads < 1:
        raise ValueError(f"threads must be positive, got {threads!r}")
    epochs, hidden = 3, 256
    n_agents = hevbook.make_env(env, preset=preset).n_agents
    if agent_steps is None:
        agent_steps = 3 * n_envs * horizon * n_agents
    if agent_steps < 1:
        raise ValueError(f"agent_steps must be positive, got {agent_steps!r}")
    load = os.getloadavg()
    # MA-POCA spends its cores as a learner of `threads` threads and a collector process of one
    # (it plays while the learner updates, then waits), SB3 as one process of `threads` threads
    poca = POCAConfig(env=env, frame=frame, preset=preset, n_envs=n_envs, horizon=horizon,
                      minibatch=minibatch, epochs=epochs, hidden=hidden, threads=threads,
                      collector_process=threads >= 2)
    sb3 = SB3PPOConfig(env=env, frame=frame, preset=preset, n_envs=n_envs, n_steps=horizon,
                       batch_size=minibatch, n_epochs=epochs, hidden=hidden, threads=threads)
    rows = []
    for label, measure in (("poca", lambda: measure_poca_throughput(poca, agent_steps)),
                           ("sb3_ppo", lambda: _sb3(sb3, agent_steps)),
                           ("poca", lambda: measure_poca_throughput(poca, agent_steps))):
        start = time.perf_counter()
        row = measure()
        row["wall_s"] = time.perf_counter() - start
        rows.append(row)
        if progress:
            print(f"{label:<8} {row['agent_steps_per_s']:8.0f} agent steps/s "
                  f"({row['agent_steps']} agent steps in {row['seconds']:.1f} s, "
                  f"{threads} threads)", flush=True)
    poca_rate = min(r["agent_steps_per_s"] for r in rows if r["trainer"] == "poca")
    sb3_rate = next(r["agent_steps_per_s"] for r in rows if r["trainer"] == "sb3_ppo")
    return {"benchmark": "train", "machine": machine_info(), "load_average_before": load,
            "settings": {"env": env, "frame": frame, "preset": preset, "n_envs": n_envs,
                         "horizon": horizon, "minibatch": minibatch, "epochs": epochs,
                         "hidden": hidden, "threads": threads, "agent_steps": agent_steps,
                         "poca_processes": 2 if poca.collector_process else 1,
                         "poca_learner_threads": threads, "poca_collector_threads": 1,
                         "sb3_threads": threads},
            "rows": rows, "poca_agent_steps_per_s": poca_rate,
            "sb3_agent_steps_per_s": sb3_rate, "ratio": poca_rate / sb3_rate,
            "target": TRAIN_TARGET, "floor": TRAIN_FLOOR}


def _sb3(config, agent_steps):
    from .ppo_sb3 import measure_sb3_throughput

    return measure_sb3_throughput(config, agent_steps)
