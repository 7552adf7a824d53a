"""MA-POCA, part 5: the update and the training loop with its curriculum and convergence rule
(:mod:`hevbook.marl.poca` gives the reading order)."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable

import numpy as np
import torch
from torch import nn

from ...data.format import write_atomic
from ..convergence import ConvergenceRule
from .config import POCAConfig, make_stage_env
from .networks import Actor, MultiCategorical, POCACritic, build_actor, build_critic
from .rollout import AsyncCollector, Experience, Rollout, VectorTeams, play, score
from .run_files import (CHECKPOINT, COMMANDS, CONFIG, CONVERGENCE, LOG, POLICY, load_run,
                        read_log_rows, save_checkpoint, write_log_rows)


# ------------------------------------------------------------------------------------------------
# Update
# ------------------------------------------------------------------------------------------------
def poca_update(actor: Actor, critic: POCACritic, optimizer: torch.optim.Optimizer,
                rollout: Rollout, config: POCAConfig, epsilon: float, beta: float,
                generator: torch.Generator) -> dict:
    """PPO epochs over a rollout with the POCA losses.

    Args:
        actor: the policy.
        critic: the critic.
        optimizer: one Adam over both.
        rollout: from :func:`~hevbook.marl.poca.rollout.collect_rollout`.
        config: epochs, minibatch, coefficients.
        epsilon: the clip of this update.
        beta: the entropy bonus of this update.
        generator: shuffles the minibatches.

    Returns:
        Mean ``policy_loss``, ``value_loss``, ``baseline_loss``, ``entropy``, ``approx_kl``,
        ``clip_fraction`` over the minibatches.
    """
    T, n, a = rollout.alive.shape
    # the minibatches are drawn from the env steps where some agent acted
    rows = torch.from_numpy(np.flatnonzero(rollout.alive.reshape(T * n, a).any(1)))
    flat = lambda x: torch.from_numpy(x.reshape(T * n, *x.shape[2:]))  # noqa: E731
    # the observations as rows of one contiguous channels-last array (no copy when the rollout
    # was played into a channels_last_view): every minibatch's gather copies whole rows, and
    # its (b, a, C, H, W) is a permuted view that the convolutions read without a copy
    obs = flat(rollout.obs).permute(0, 1, 3, 4, 2).contiguous()
    alive, actions = flat(rollout.alive), flat(rollout.actions)
    old_logp, old_values = flat(rollout.logp), flat(rollout.values)
    old_baselines, returns = flat(rollout.baselines), flat(rollout.returns)
    advantages = returns - old_baselines
    steps = len(rows)
    per_batch = max(1, config.minibatch // a)
    stats: dict[str, list] = {k: [] for k in ("policy_loss", "value_loss", "baseline_loss",
                                              "entropy", "approx_kl", "clip_fraction")}
    params = list(actor.parameters()) + list(critic.parameters())
    for _ in range(config.epochs):
        order = rows[torch.randperm(steps, generator=generator)]
        for start in range(0, steps, per_batch):
            idx = order[start:start + per_batch]
            m = alive[idx]
            # index_select copies whole rows: three times faster than indexing obs[idx]
            o = obs.index_select(0, idx).permute(0, 1, 4, 2, 3)  # (b, a, C, H, W)
            # the actor reads every slot (absent ones are zeros) and the absent are dropped after:
            # cheaper than copying out the live observations
            logits = actor(o.reshape(-1, *o.shape[2:]))
            dist = MultiCategorical([lg[m.reshape(-1)] for lg in logits])
            logp = dist.log_prob(actions[idx][m])
            entropy = dist.entropy().mean()
            adv = advantages[idx][m]
            if config.normalize_advantages and adv.numel() > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            ratio = torch.exp(logp - old_logp[idx][m])
            policy_loss = -torch.min(ratio * adv,
                                     ratio.clamp(1 - epsilon, 1 + epsilon) * adv).mean()
            # one encoding of the observations for the value and every baseline
            value, baseline = critic.value_and_baselines(critic.encode(o), actions[idx], m)
            target = returns[idx]
            # the group value regresses on every live agent's return
            value_b = value[:, None].expand_as(target)
            value_loss = _clipped_mse(value_b, old_values[idx][:, None].expand_as(target),
                                      target, epsilon, m)
            baseline_loss = _clipped_mse(baseline, old_baselines[idx], target, epsilon, m)
            loss = (policy_loss + config.value_coef * (value_loss + config.baseline_coef *
                                                        baseline_loss) - beta * entropy)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, config.max_grad_norm, foreach=True)
            optimizer.step()
            with torch.no_grad():
                log_ratio = logp - old_logp[idx][m]
                stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                stats["clip_fraction"].append(float(((ratio - 1).abs() > epsilon).float().mean()))
            stats["policy_loss"].append(float(policy_loss.detach()))
            stats["value_loss"].append(float(value_loss.detach()))
            stats["baseline_loss"].append(float(baseline_loss.detach()))
            stats["entropy"].append(float(entropy.detach()))
    return {k: float(np.mean(v)) for k, v in stats.items()}


def _clipped_mse(pred, old, target, epsilon, mask):
    """PPO's clipped value loss over the masked entries."""
    clipped = old + (pred - old).clamp(-epsilon, epsilon)
    loss = torch.max((pred - target) ** 2, (clipped - target) ** 2)
    return loss[mask].mean()

# ------------------------------------------------------------------------------------------------
# Training loop: the schedules, the curriculum, convergence
# ------------------------------------------------------------------------------------------------
def _schedule(start: float, end: float, progress: float) -> float:
    return start + (end - start) * min(max(progress, 0.0), 1.0)

def train_poca(config: POCAConfig, total_agent_steps: int, out: str, resume: bool = False,
               progress: bool = True, checkpoint_every: int = 10,
               on_update: Callable[[dict], None] | None = None,
               convergence: ConvergenceRule | None = None,
               max_agent_steps: int | None = None, replace_rule: bool = False) -> dict:
    """Train MA-POCA until ``total_agent_steps`` agent steps, checkpointing into ``out``; with
    a ``convergence`` rule, on past them until the training success is flat or
    ``max_agent_steps`` is reached.

    ``out`` holds ``config.json``, ``checkpoint.pt`` (actor, critic and optimiser
    ``state_dict`` objects, counters and random states, written atomically every
    ``checkpoint_every`` updates, at the end and when interrupted), ``policy.pt`` (the actor
    alone) and ``log.csv`` (one row per update; TensorBoard scalars too when ``tensorboard``
    is installed). With
    ``resume`` the run continues from the checkpoint: the networks, optimiser, counters,
    curriculum stage and random streams are restored; the env copies start new episodes (the
    episodes in flight are not saved).

    The learning rate, beta and epsilon go from their first to their final values over
    ``total_agent_steps``. A run with a ``convergence`` rule then keeps training at the final
    values (a constant tail: give ``lr_final`` a floor above 0), checking the rule after every
    update on the rows of the curriculum's last stage (:func:`final_stage_rows`; a run still in
    an earlier stage has not converged), and stops when it holds or at ``max_agent_steps``; the
    rule is saved as ``convergence.json`` beside the config.

    Args:
        config: the run's hyperparameters.
        total_agent_steps: stop after this many agent steps (decisions of live agents).
        out: the run directory: new or empty, or the run to resume.
        resume: continue the run in ``out``.
        progress: show a progress bar.
        checkpoint_every: updates between checkpoints.
        on_update: called with each update's log row.
        convergence: train on past ``total_agent_steps`` until this rule holds
            (:class:`~hevbook.marl.convergence.ConvergenceRule`); ``None``: stop there.
        max_agent_steps: with ``convergence``, the cap (at least ``total_agent_steps``).
        replace_rule: on ``resume``, a run saved with another convergence rule adopts
            ``convergence`` (and says so) instead of refusing; a run the old rule stopped goes
            on until the new one holds or the cap.

    Returns:
        The last log row; with ``convergence``, also ``"convergence"``: the rule's
        :meth:`~hevbook.marl.convergence.ConvergenceRule.check` at the end (its
        ``converged`` is false for a run stopped by the cap).

    Raises:
        ValueError: bad arguments, a non-empty ``out`` without ``resume``, or a ``resume``
            whose saved config (other than in ``threads``) or, without ``replace_rule``,
            convergence rule differs.
    """
    from tqdm import tqdm

    if isinstance(total_agent_steps, bool) or not isinstance(total_agent_steps, int) \
            or total_agent_steps < 1:
        raise ValueError(f"total_agent_steps must be a positive integer, got "
                         f"{total_agent_steps!r}")
    if convergence is None:
        if max_agent_steps is not None:
            raise ValueError(f"max_agent_steps ({max_agent_steps!r}) needs a convergence "
                             f"rule; without one the run stops at total_agent_steps")
        cap = total_agent_steps
    else:
        if not isinstance(convergence, ConvergenceRule):
            raise ValueError(f"convergence must be a ConvergenceRule or None, got "
                             f"{convergence!r}")
        if isinstance(max_agent_steps, bool) or not isinstance(max_agent_steps, int) \
                or max_agent_steps < total_agent_steps:
            raise ValueError(f"max_agent_steps must be an integer of at least "
                             f"total_agent_steps ({total_agent_steps}), got "
                             f"{max_agent_steps!r}")
        cap = max_agent_steps
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be positive, got {checkpoint_every!r}")
    torch.set_num_threads(config.threads)
    os.makedirs(out, exist_ok=True)
    ckpt_path, log_path = os.path.join(out, CHECKPOINT), os.path.join(out, LOG)
    state = None
    if resume and os.path.exists(ckpt_path):
        saved, state = load_run(out)
        diff = {f.name: (getattr(saved, f.name), getattr(config, f.name))
                for f in dataclasses.fields(config)
                if f.name != "threads" and getattr(saved, f.name) != getattr(config, f.name)}
        if diff:  # the thread count may change between runs of a resume; nothing else may
            raise ValueError(f"--resume with a config that differs from the run in {out!r}: "
                             f"{diff} (saved, given)")
    elif resume is False and set(os.listdir(out)) - {COMMANDS}:
        raise ValueError(f"run directory {out!r} is not empty; allowed: a new or empty "
                         f"directory, or resume=True to continue the run in it")
    rule_path = os.path.join(out, CONVERGENCE)
    rule_text = convergence.to_json() if convergence is not None else None
    if state is not None:
        saved_rule = open(rule_path).read() if os.path.exists(rule_path) else None
        if saved_rule != rule_text:
            if not (replace_rule and saved_rule is not None and rule_text is not None):
                raise ValueError(f"--resume with another convergence rule than the run in "
                                 f"{out!r}: {saved_rule} (saved), {rule_text} (given); "
                                 "replace_rule=True adopts the given one")
            print(f"train_poca: {out}: the convergence rule {saved_rule} is replaced by "
                  f"{rule_text}; the run goes on until the new rule holds or its cap")
    write_atomic(os.path.join(out, CONFIG), lambda f: f.write(config.to_json().encode()))
    if rule_text is not None:
        write_atomic(rule_path, lambda f: f.write(rule_text.encode()))

    torch.manual_seed(config.seed)
    stages = config.stages()
    env0 = make_stage_env(config, stages[0])
    shape0, space0 = env0.observation_space(env0.possible_agents[0]).shape, \
        env0.action_space(env0.possible_agents[0])
    for preset in stages[1:]:
        e = make_stage_env(config, preset)
        if (e.observation_space(e.possible_agents[0]).shape != shape0
                or e.action_space(e.possible_agents[0]) != space0
                or len(e.possible_agents) != len(env0.possible_agents)):
            raise ValueError(f"curriculum stage {preset!r} has other spaces or agents than "
                             f"stage {stages[0]!r}; allowed: stages with the same spaces")
    actor, critic = build_actor(config, env0), build_critic(config, env0)
    # fused: one kernel for every parameter's step, a third of the time of the default loop
    optimizer = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()),
                                 lr=config.lr, fused=True)
    generator = torch.Generator().manual_seed(config.seed)
    counters = {"update": 0, "agent_steps": 0, "env_steps": 0, "episodes": 0, "stage": 0,
                "wall_s": 0.0}
    recent: list[dict] = []
    if state is not None:
        actor.load_state_dict(state["actor"])
        critic.load_state_dict(state["critic"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        counters.update({k: (float(v) if k == "wall_s" else int(v))
                         for k, v in state["counters"].items()})
        recent = json.loads(state["recent"])
    rows = read_log_rows(log_path, counters["update"])

    collector = (AsyncCollector(config, shape0, len(env0.possible_agents))
                 if config.collector_process else None)
    teams = None

    def start_stage():
        """New env copies of the current stage; with a collector, its first rollout starts."""
        nonlocal teams
        preset = stages[counters["stage"]]
        seed, first = config.seed * 1000 + counters["stage"], counters["update"] * 1000
        if collector is None:
            teams = VectorTeams(lambda: make_stage_env(config, preset), config.n_envs, seed,
                                start_episode=first)
        else:
            collector.reset_teams(preset, seed, first, config.seed * 7919 + counters["update"])
            collector.request(actor)

    def next_experience() -> Experience:
        if collector is None:
            return play(actor, teams, config.horizon, generator)
        exp = collector.receive()
        collector.request(actor)  # the next rollout plays while this one trains
        return exp

    def checkpoint():
        save_checkpoint(ckpt_path, {
            "actor": actor.state_dict(), "critic": critic.state_dict(),
            "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
            "torch_rng": torch.get_rng_state(), "counters": dict(counters),
            "recent": json.dumps(recent)})
        save_checkpoint(os.path.join(out, POLICY), {"actor": actor.state_dict()})
        write_log_rows(log_path, rows)

    writer = None
    try:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(os.path.join(out, "tensorboard"))
    except ImportError:  # TensorBoard is optional
        pass

    def done() -> bool:
        if counters["agent_steps"] >= cap:
            return True
        if counters["agent_steps"] < total_agent_steps:
            return False
        # past the nominal steps a rule is set; it reads the last stage of a curriculum only
        return convergence.check(final_stage_rows(rows, len(stages)))["converged"]

    bar = tqdm(total=total_agent_steps, initial=min(counters["agent_steps"], total_agent_steps),
               disable=not progress, unit=" agent steps", dynamic_ncols=True)
    row = rows[-1] if rows else {}
    try:
        start_stage()
        while not done():
            start = time.perf_counter()
            frac = counters["agent_steps"] / total_agent_steps
            lr = _schedule(config.lr, config.lr_final, frac)
            beta = _schedule(config.beta, config.beta_final, frac)
            epsilon = _schedule(config.epsilon, config.epsilon_final, frac)
            for group in optimizer.param_groups:
                group["lr"] = lr
            actor.eval(), critic.eval()
            exp = next_experience()
            rollout = score(critic, exp, config.gamma, config.lam)
            actor.train(), critic.train()
            losses = poca_update(actor, critic, optimizer, rollout, config, epsilon, beta,
                                 generator)
            steps = int(rollout.alive.sum())
            counters["update"] += 1
            counters["agent_steps"] += steps
            counters["env_steps"] += int(rollout.alive.any(2).sum())
            finished = exp.finished
            counters["episodes"] += len(finished)
            recent = (recent + finished)[-config.promote_window:]
            elapsed = time.perf_counter() - start
            counters["wall_s"] += elapsed
            mean = lambda k: (float(np.mean([e[k] for e in recent]))  # noqa: E731
                              if recent else float("nan"))
            row = {**{k: counters[k] for k in ("update", "agent_steps", "env_steps",
                                               "episodes", "stage")},
                   "preset": stages[counters["stage"]], "return": mean("return"),
                   "length": mean("length"), "success": mean("success"),
                   "delivered": mean("delivered"), **losses, "lr": lr, "beta": beta,
                   "epsilon": epsilon, "agent_steps_per_s": steps / elapsed,
                   "wall_s": counters["wall_s"]}
            rows.append(row)
            if writer is not None:
                for k, v in row.items():
                    if isinstance(v, (int, float)):
                        writer.add_scalar(k, v, counters["agent_steps"])
            if on_update is not None:
                on_update(row)
            bar.update(max(0, min(steps, total_agent_steps - bar.n)))
            bar.set_postfix(success=f"{row['success']:.2f}", ret=f"{row['return']:.2f}",
                            stage=counters["stage"])
            promote = (counters["stage"] + 1 < len(stages)
                       and len(recent) >= config.promote_window
                       and row["success"] >= config.promote_success)
            if promote:
                counters["stage"] += 1
                recent = []
                if collector is not None:
                    collector.receive()  # a rollout of the finished stage: not trained on
                start_stage()
            if counters["update"] % checkpoint_every == 0 or promote:
                checkpoint()
    except KeyboardInterrupt:
        checkpoint()  # the last complete update is kept; run again with resume=True
        raise
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        if collector is not None:
            collector.close()
    checkpoint()
    if convergence is not None:
        row = {**row, "convergence": convergence.check(final_stage_rows(rows, len(stages)))}
    return row


def final_stage_rows(rows: list[dict], stages: int) -> list[dict]:
    """The log rows of a run's last curriculum stage (all of them without a curriculum): what
    its convergence and learning speed are read from, since an earlier stage's success is
    another task's.

    Args:
        rows: log rows in order, each with ``stage``.
        stages: how many stages the run has (1 without a curriculum).

    Returns:
        The rows whose ``stage`` is the last one.
    """
    return [r for r in rows if int(r.get("stage", 0)) == stages - 1]
