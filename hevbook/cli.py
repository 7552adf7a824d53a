"""The ``hevbook`` command: ``hevbook VERB --option value``; ``hevbook VERB --help`` for each."""

from __future__ import annotations

import argparse
import sys


def _cmd_envs(args) -> int:
    import hevbook

    for name in hevbook.ENV_NAMES:
        env = hevbook.make_env(name)
        obs = env.observation_space(env.possible_agents[0]).shape
        print(f"{name}: {env.n_agents} agents, observation {obs} "
              f"({', '.join(env.sensor.channel_names)}), state {env.state_space.shape}, "
              f"ground truth {(len(env.GT_CHANNELS), *env.GT_GRID)} "
              f"({', '.join(c.name for c in env.GT_CHANNELS)})")
        for frame in hevbook.FRAMES:
            space = hevbook.make_env(name, frame=frame).action_space(env.possible_agents[0])
            print(f"    frame {frame:<12} action space {space}")
        print(f"    options: " + ", ".join(f"{k}={o.default!r}" for k, o in env.OPTIONS.items()))
        print(f"    presets: " + (", ".join(f"{k} {v}" for k, v in env.PRESETS.items()) or "none"))
    return 0


def _cmd_baselines(args) -> int:
    import numpy as np

    import hevbook
    from .envs.heuristics import heuristic_policy
    from .envs.rollout import RandomPolicy, run_episode

    if args.episodes < 1:
        print(f"hevbook baselines: --episodes must be positive, got {args.episodes}",
              file=sys.stderr)
        return 2
    print(f"{'env':<20} {'frame':<12} {'policy':<10} {'return':>14} {'success':>8} "
          f"{'length':>8}   ({args.episodes} episodes, seeds {args.seed}..)")
    for name in args.env or hevbook.ENV_NAMES:
        for frame in args.frame or hevbook.FRAMES:
            env = hevbook.make_env(name, frame=frame)
            for label in ("random", "heuristic"):
                results = []
                for k in range(args.episodes):
                    seed = args.seed + k
                    policy = RandomPolicy(seed) if label == "random" else heuristic_policy(name)
                    results.append(run_episode(env, policy, seed=seed))
                ret = np.array([r.episode_return for r in results])
                print(f"{name:<20} {frame:<12} {label:<10} {ret.mean():7.2f} +- {ret.std():4.2f} "
                      f"{np.mean([r.success for r in results]):8.2f} "
                      f"{np.mean([r.length for r in results]):8.1f}", flush=True)
    return 0


def _cmd_bench(args) -> int:
    from . import bench
    from .profiles import get_profile
    from .provenance import source_commit, write_json

    if args.what not in bench.BENCHMARKS and args.what != "all":
        print(f"hevbook bench: unknown benchmark {args.what!r}; allowed: "
              f"{list(bench.BENCHMARKS)}, or all for every one", file=sys.stderr)
        return 2
    if args.what == "all":
        return _bench_all(args)
    if args.what == "render":
        return _bench_render(args)
    if args.what == "perception":
        return _bench_perception(args)
    if args.what == "train":
        return _bench_train(args)
    steps = args.steps if args.steps is not None else get_profile().bench_steps
    if steps < 1:
        print(f"hevbook bench: --steps must be positive, got {steps}", file=sys.stderr)
        return 2
    result = bench.bench_envs(steps=steps, repeats=args.repeats, envs=args.env,
                              frames=args.frame)
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = source_commit()
    if args.json:
        write_json(result, args.json)
    rows = result["rows"]
    peer = result["peer"]
    worst = min(rows, key=lambda r: r["steps_per_s"])
    where = f"; results in {args.json}" if args.json else ""
    peer_s = f", mpe2 {peer['steps_per_s']:.0f} steps/s" if peer else " (mpe2 not installed)"
    print(f"bench envs: {len(rows)} runs, slowest {worst['env']}/{worst['frame']} "
          f"{worst['steps_per_s']:.0f} steps/s{peer_s}{where}")
    return 0


def _cmd_collect(args) -> int:
    from .data import record_dataset

    options = _parse_settings(args.set)
    if args.max_steps is not None:
        options["max_steps"] = args.max_steps
    manifest = record_dataset(args.env, args.episodes, args.out, policy=args.policy,
                              seed=args.seed, resume=args.resume,
                              samples_per_shard=args.samples_per_shard, env_options=options,
                              frame=args.frame, progress=not args.no_progress,
                              episode_steps=args.episode_steps, visibility=args.visibility,
                              visibility_range=args.visibility_range,
                              visibility_occlusion=args.occlusion,
                              image_size=_parse_image_size(args.image_size))
    state = "complete" if manifest["complete"] else "incomplete"
    print(f"collect {args.env}: {manifest['samples']} samples, {manifest['episodes_recorded']} "
          f"episodes, {len(manifest['shards'])} shards ({state}) in {args.out}")
    return 0


def _cmd_train_perception(args) -> int:
    import dataclasses

    from .perception import HEVCVTConfig, PerceptionTrainConfig, train_perception
    from .profiles import get_profile

    profile = get_profile()
    alpha = None if str(args.focal_alpha).lower() == "none" else float(args.focal_alpha)
    geometry = tuple(name.strip() for name in args.geometry.split(",") if name.strip())
    model = HEVCVTConfig(backbone=args.backbone or profile.perception_backbone,
                         cnn_width=args.width, dim=args.dim,
                         rig_embedding=not args.no_rig_embedding,
                         ray_embedding=not args.no_ray_embedding, grounding=args.grounding,
                         geometry=geometry, agent_splat=not args.no_agent_splat,
                         ray_centres=args.ray_centres)
    config = PerceptionTrainConfig(
        data=args.data, target=args.target, out=args.out,
        steps=args.steps if args.steps is not None else profile.perception_steps,
        batch_size=args.batch_size, lr=args.lr, focal_alpha=alpha, val_fraction=args.val_fraction,
        seed=args.seed, threads=args.threads, device=args.device,
        checkpoint_every=args.checkpoint_every, max_minutes=args.max_minutes,
        loss_cells=args.loss_cells, sampler=args.sampler, flip_east_west=args.flip_east_west,
        pose_weight=args.pose_weight, model=model)
    if args.resume:  # a resumed run keeps its saved config; only these may change
        import json
        import os

        path = os.path.join(args.out, "config.json")
        if os.path.isfile(path):
            with open(path) as f:
                values = json.load(f)["train"]
            values["device"] = args.device  # a run may resume on another machine
            saved = PerceptionTrainConfig.from_dict(values)
            config = dataclasses.replace(saved, threads=args.threads,
                                         max_minutes=args.max_minutes,
                                         checkpoint_every=args.checkpoint_every)
    train_perception(config, resume=args.resume, progress=not args.no_progress)
    return 0


def _bench_perception(args) -> int:
    from .perception.benchmark import bench_perception
    from .provenance import source_commit, write_json

    if args.steps is not None and args.steps < 1:
        print(f"hevbook bench: --steps must be positive, got {args.steps}", file=sys.stderr)
        return 2
    result = bench_perception(steps=args.steps, repeats=args.repeats)
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = source_commit()
    if args.json:
        write_json(result, args.json)
    cpu = next(r for r in result["rows"] if r["scale"] == "cpu")
    flag = "meets" if cpu["meets_targets"] else "misses"
    where = f"; results in {args.json}" if args.json else ""
    load = result["load_average_before"]
    print(f"bench perception: CPU scale {cpu['parameters']:,} parameters, train step "
          f"{cpu['train_step_ms_batch4']:.0f} ms (batch 4), inference "
          f"{cpu['inference_samples_per_s_batch1']:.0f} samples/s (batch 1), "
          f"{result['threads']} threads, load {load[0]:.2f} before: {flag} the targets{where}")
    return 0


def _parse_image_size(text: str | None) -> tuple[int, int] | None:
    """``WIDTHxHEIGHT`` (``"240x112"``) as ``(width, height)``; ``None`` stays ``None`` (the
    rig's default)."""
    if text is None:
        return None
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise ValueError(f"--image-size expects WIDTHxHEIGHT in pixels, e.g. 240x112, "
                         f"got {text!r}")
    return int(parts[0]), int(parts[1])


def _parse_settings(pairs) -> dict:
    """``KEY=VALUE`` pairs (VALUE as JSON, else a plain string) as a dict."""
    import json

    out = {}
    for pair in pairs or ():
        if "=" not in pair:
            raise ValueError(f"--set expects KEY=VALUE, got {pair!r}")
        key, value = pair.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _cmd_train(args) -> int:
    import dataclasses
    import json
    import os
    import signal
    from datetime import datetime, timezone

    from .provenance import source_commit

    if args.steps < 1:
        raise ValueError(f"--steps must be positive, got {args.steps}")
    settings = _parse_settings(args.set)
    fields = dict(env=args.env, frame=args.frame, seed=args.seed, threads=args.threads)
    if args.preset is not None:
        fields["preset"] = args.preset
    if args.curriculum:
        fields["curriculum"] = tuple(args.curriculum.split(","))
    for flag in ("n_envs", "lr", "beta"):
        if getattr(args, flag) is not None:
            fields[flag] = getattr(args, flag)
    if args.trainer == "poca":
        from .marl.poca import POCAConfig, train_poca

        known = {f.name for f in dataclasses.fields(POCAConfig)}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ValueError(f"unknown MA-POCA settings {unknown}; allowed: {sorted(known)}")
        config = POCAConfig(**{**fields, **settings})
        run = lambda: train_poca(config, args.steps, args.out, resume=args.resume,  # noqa: E731
                                 progress=not args.no_progress,
                                 checkpoint_every=args.checkpoint_every)
    else:
        from .marl.ppo_sb3 import SB3PPOConfig, train_sb3_ppo

        known = {f.name for f in dataclasses.fields(SB3PPOConfig)}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ValueError(f"unknown SB3 PPO settings {unknown}; allowed: {sorted(known)}")
        if "curriculum" in fields:
            raise ValueError("--curriculum is for --trainer poca; the SB3 baseline trains on "
                             "one preset")
        if "beta" in fields:  # SB3 calls the entropy bonus ent_coef
            fields["ent_coef"] = fields.pop("beta")
        config = SB3PPOConfig(**{**fields, **settings})
        run = lambda: train_sb3_ppo(config, args.steps, args.out, resume=args.resume,  # noqa: E731
                                    progress=not args.no_progress)
    print(f"hevbook train: {args.trainer} config\n" + json.dumps(dataclasses.asdict(config),
                                                               indent=2, sort_keys=True),
          flush=True)
    if not args.resume and os.path.isdir(args.out) and os.listdir(args.out):
        raise ValueError(f"run directory {args.out!r} is not empty; allowed: a new or empty "
                         f"directory, or --resume to continue the run in it")
    os.makedirs(args.out, exist_ok=True)
    log_path = os.path.join(args.out, "commands.json")
    history = []
    if os.path.exists(log_path):
        with open(log_path) as f:
            history = json.load(f)
    history.append({"command": "hevbook " + " ".join(args.argv), "commit": source_commit(),
                    "started": datetime.now(timezone.utc).isoformat(timespec="seconds")})
    from .data.format import write_atomic

    write_atomic(log_path, lambda f: f.write(json.dumps(history, indent=2).encode()))
    signal.signal(signal.SIGTERM, _raise_interrupt)  # a killed run checkpoints like Ctrl-C
    row = run()
    print(f"hevbook train: {args.out} at {row.get('agent_steps')} agent steps, success "
          f"{float(row.get('success', float('nan'))):.2f} over the last episodes")
    return 0


def _cmd_evaluate(args) -> int:
    from .provenance import source_commit, write_json
    from .marl.evaluate import evaluate_runs

    result = evaluate_runs(args.runs, args.episodes, seed=args.seed,
                           baselines=not args.no_baselines, deterministic=args.deterministic,
                           progress=True)
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = source_commit()
    across = result["across_runs"]
    print(f"across {len(args.runs)} runs (IQM [95% CI]): " + ", ".join(
        f"{k} {v['iqm']:.2f} [{v['low']:.2f}, {v['high']:.2f}]" for k, v in across.items()))
    if args.json:
        write_json(result, args.json)
        print(f"results in {args.json}")
    return 0


def _cmd_experiment(args) -> int:
    import signal

    from . import experiments
    from .experiments.tables import write_summary
    from .profiles import get_profile

    profile = get_profile(args.profile).name
    work = args.work or experiments.default_work_dir(profile)
    results = args.results or experiments.default_results_dir(profile)
    if args.threads < 1:
        raise ValueError(f"--threads must be a positive integer, got {args.threads}")
    if sum(map(bool, (args.list, args.run, args.summary, args.cost, args.examples))) > 1:
        raise ValueError("--list, --run, --summary, --cost and --examples go one at a time")
    if args.ray is not None:
        given = [name for name, on in (("--jobs", args.jobs is not None), ("--list", args.list),
                                       ("--run", args.run), ("--summary", args.summary),
                                       ("--cost", args.cost), ("--examples", args.examples))
                 if on]
        if given:
            raise ValueError(f"--ray does not go with {' or '.join(given)}: it runs every "
                             f"unfinished run on the cluster, as many at once as the cluster "
                             f"has CPUs (--list prints the commands instead)")
    if args.retries is not None and args.ray is None:
        raise ValueError(f"--retries {args.retries} is for --ray (a local run is resumed by "
                         f"running the command again)")
    if args.examples:
        if args.kind != "perception":
            raise ValueError(f"--examples is for the perception grid, not {args.kind!r}")
        written = experiments.runner.write_missing_examples(profile, work, results, args.only,
                                                            args.threads)
        print(f"experiment perception: wrote {len(written)} example files"
              + "".join(f"\n  {p}" for p in written))
        return 0
    if args.cost:
        cost = experiments.grid_cost(profile)
        print(f"experiment {profile} grids: {cost['runs']['perception']} perception runs, "
              f"{cost['runs']['marl']} MARL runs; about " + ", ".join(
                  f"{k} {v:.1f}" for k, v in cost["cpu_hours"].items())
              + f" CPU-hours ({cost['total_cpu_hours']:.1f} in all, one thread a run)")
        return 0
    if args.list:
        try:
            for run in experiments.grid(args.kind, profile, args.only):
                done = experiments.read_result(results, run) is not None
                print(" ".join(experiments.run_command(run, args.work, args.results,
                                                       args.threads))
                      + ("  # done" if done else ""), flush=True)
        except BrokenPipeError:  # the list piped into head, say
            sys.stdout = None
        return 0
    if args.run:
        signal.signal(signal.SIGTERM, _raise_interrupt)  # a killed run checkpoints
        result = experiments.execute(args.kind, profile, args.run, work, results,
                                     threads=args.threads, progress=not args.no_progress,
                                     command="hevbook " + " ".join(args.argv))
        stored = experiments.storage.result_path(
            results, experiments.find_run(args.kind, profile, args.run))
        print(f"experiment {args.kind}: {args.run} finished; result in {stored}")
        return 0 if result else 1
    if args.ray is not None:
        from .experiments import cluster

        try:
            cluster.require_ray()
        except ImportError as err:
            print(f"hevbook experiment: {err}", file=sys.stderr)
            return 2
        out = cluster.run_grid_on_ray(
            args.kind, profile, address=args.ray or None, only=args.only, work_dir=work,
            results_dir=results, threads=args.threads,
            retries=cluster.DEFAULT_RETRIES if args.retries is None else args.retries,
            progress=not args.no_progress)
        nodes = ", ".join(f"{node}: {n}" for node, n in sorted(out["nodes"].items()))
        print(f"experiment {args.kind} on Ray: {len(out['finished'])} runs finished, "
              f"{len(out['skipped'])} were done already, {len(out['failed'])} failed, "
              f"{len(out['retried'])} submitted again after their worker died"
              + (f"; finished per node: {nodes}; {out['seconds']:.1f} s" if nodes else "")
              + "".join(f"\n  {k}: {v}" for k, v in out["failed"].items()))
        if out["failed"]:
            return 1
    elif not args.summary:
        out = experiments.run_grid(args.kind, profile,
                                   jobs=1 if args.jobs is None else args.jobs, only=args.only,
                                   work_dir=work, results_dir=results, threads=args.threads,
                                   progress=not args.no_progress)
        print(f"experiment {args.kind}: {len(out['finished'])} runs finished, "
              f"{len(out['skipped'])} were done already, {len(out['failed'])} failed"
              + "".join(f"\n  {k}: see {v}" for k, v in out["failed"].items()))
        if out["failed"]:
            return 1
    table = write_summary(results, args.kind)
    print(table["markdown"], end="")
    return 0


def _bench_train(args) -> int:
    from .marl.benchmark import bench_train
    from .provenance import source_commit, write_json

    if args.steps is not None and args.steps < 1:
        print(f"hevbook bench: --steps must be positive, got {args.steps}", file=sys.stderr)
        return 2
    result = bench_train(agent_steps=args.steps, env=(args.env or ["push_block"])[0],
                         frame=(args.frame or ["world"])[0])
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = source_commit()
    if args.json:
        write_json(result, args.json)
    where = f"; results in {args.json}" if args.json else ""
    verdict = ("meets the target" if result["ratio"] >= result["target"] else
               "meets the floor" if result["ratio"] >= result["floor"] else "below the floor")
    print(f"bench train: MA-POCA {result['poca_agent_steps_per_s']:.0f} agent steps/s, SB3 PPO "
          f"{result['sb3_agent_steps_per_s']:.0f}, ratio {result['ratio']:.2f} (target >= "
          f"{result['target']:g}, floor {result['floor']:g}: {verdict}), "
          f"{result['settings']['threads']} threads, load "
          f"{result['load_average_before'][0]:.2f} before{where}")
    return 0


def _bench_render(args) -> int:
    from . import bench
    from .provenance import source_commit, write_json

    frames = args.steps if args.steps is not None else 100
    if frames < 1:
        print(f"hevbook bench: --steps must be positive, got {frames}", file=sys.stderr)
        return 2
    result = bench.bench_render(frames=frames, repeats=args.repeats, envs=args.env)
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = source_commit()
    if args.json:
        write_json(result, args.json)
    rows = result["rows"]
    worst = max(rows, key=lambda r: r["rig_6_cameras_ms"])
    slowest = max(rows, key=lambda r: r["image_paper_ms"])
    where = f"; results in {args.json}" if args.json else ""
    print(f"bench render: {len(rows)} envs on one core, slowest 6-camera rig "
          f"{worst['rig_6_cameras_ms']:.2f} ms ({worst['env']}, target <= "
          f"{worst['target_rig_6_cameras_ms']:g} ms), slowest 480x224 image "
          f"{slowest['image_paper_ms']:.2f} ms ({slowest['env']}, target <= "
          f"{slowest['target_image_paper_ms']:g} ms){where}")
    return 0


def _bench_all(args) -> int:
    import os
    from datetime import datetime, timezone

    from . import bench
    from .provenance import source_commit, write_json

    if args.steps is not None and args.steps < 1:
        print(f"hevbook bench: --steps must be positive, got {args.steps}", file=sys.stderr)
        return 2
    # by default named after the day the run starts (UTC, as its "date"); the folder is made
    # before the run, so a path that cannot be written fails before the benchmarks, not after
    day = datetime.now(timezone.utc).date().isoformat()
    path = args.json or os.path.join("results", "bench", f"all-{day}.json")
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    result = bench.bench_all(steps=args.steps, repeats=args.repeats, envs=args.env,
                             frames=args.frame)
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = source_commit()
    write_json(result, path)
    ran = ", ".join(f"{name} {out['seconds']:.1f} s" for name, out in result["benchmarks"].items())
    skipped = "".join(f"; {name} skipped ({why})" for name, why in result["skipped"].items())
    print(f"bench all: {ran}{skipped}; results in {path}")
    return 0


def _add_env_frame_filters(parser: argparse.ArgumentParser) -> None:
    """The ``--env`` and ``--frame`` options that narrow a verb to some envs and frames."""
    import hevbook

    parser.add_argument("--env", action="append", choices=list(hevbook.ENV_NAMES),
                        help="only this env (repeatable)")
    parser.add_argument("--frame", action="append", choices=list(hevbook.FRAMES),
                        help="only this frame (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    import hevbook

    parser = argparse.ArgumentParser(
        prog="hevbook", description="The Herd's Eye View, rebuilt: environments, sensors, "
        "perception and multi-agent training.")
    parser.add_argument("--version", action="version", version=f"hevbook {hevbook.__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    p = sub.add_parser("envs", help="list the environments, frames, spaces, options, presets",
                       description="List every environment with its spaces, options and presets."
                       "  Example: hevbook envs")
    p.set_defaults(func=_cmd_envs)
    p = sub.add_parser("baselines", help="returns of random and scripted teams per env and frame",
                       description="Play random and scripted (heuristic) teams on fixed seeds "
                       "and print mean return, success rate and episode length.  Example: "
                       "hevbook baselines --episodes 20 --frame world")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy (default 10)")
    p.add_argument("--seed", type=int, default=1000, help="first episode seed (default 1000)")
    _add_env_frame_filters(p)
    p.set_defaults(func=_cmd_baselines)
    p = sub.add_parser("bench", help="run a benchmark (envs, render, or all of them)",
                       description="Measure throughput: envs beside a peer in the same run, "
                       "render against absolute times on one core; all runs every benchmark "
                       "and writes one JSON file with the machine, date, command and commit.  "
                       "Examples: hevbook bench envs --steps 2000 --json bench-envs.json; "
                       "hevbook bench render --json bench-render.json; hevbook bench all")
    p.add_argument("what", help="which benchmark: envs, render, perception, train, or all (every "
                   "benchmark; its JSON goes to results/bench/all-DATE.json unless --json "
                   "says where)")
    p.add_argument("--steps", type=int, default=None,
                   help="env steps per measurement (default: the profile's bench_steps for "
                   "envs, 100 rendered states for render; with all, the size of each one)")
    p.add_argument("--repeats", type=int, default=3, help="measurements per row; best is kept")
    _add_env_frame_filters(p)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.set_defaults(func=_cmd_bench)
    from .data.recorder import DEFAULT_SAMPLES_PER_SHARD
    from .perception.grounding import GEOMETRIES, GROUNDINGS
    from .perception.model import RAY_CENTRES
    from .perception.train import LOSS_CELLS, SAMPLERS
    p = sub.add_parser("collect", help="record a perception dataset (camera images + ground truth)",
                       description="Play a team and record every agent's camera images with "
                       "the ground-truth grids in the three frames, in shards of whole episodes. "
                       "Episode e uses seed SEED + e; --resume continues an interrupted "
                       "recording and gives the same dataset.  Example: hevbook collect --env "
                       "push_block --episodes 20 --out data/push_block")
    p.add_argument("--env", required=True, choices=list(hevbook.ENV_NAMES), help="the env")
    p.add_argument("--episodes", type=int, required=True, help="episodes in the dataset")
    p.add_argument("--out", required=True, help="the dataset directory (new or empty, or the "
                   "one to resume)")
    p.add_argument("--resume", action="store_true",
                   help="continue the recording in --out after its last complete shard")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default 0)")
    p.add_argument("--policy", choices=["heuristic", "random"], default="heuristic",
                   help="the team that plays (default heuristic)")
    p.add_argument("--samples-per-shard", type=int, default=DEFAULT_SAMPLES_PER_SHARD,
                   help=f"close a shard at the first episode end after this many samples "
                   f"(default {DEFAULT_SAMPLES_PER_SHARD})")
    p.add_argument("--frame", choices=list(hevbook.FRAMES), default="world",
                   help="frame of the team's controller (the ground truth has all three)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="decisions per episode before truncation (default: the env's)")
    p.add_argument("--set", action="append", metavar="OPTION=VALUE",
                   help="any other env option, VALUE as JSON (repeatable), e.g. --set "
                   "rotate_arena=false")
    p.add_argument("--episode-steps", type=int, default=None, metavar="N",
                   help="record only the first N decisions of each episode (default: all)")
    p.add_argument("--visibility", action="store_true",
                   help="also store each sample's per-cell visibility masks, one per frame")
    p.add_argument("--visibility-range", type=float, default=None, metavar="M",
                   help="with --visibility, cells farther than M metres from every camera "
                   "count as unseen (default: no limit)")
    p.add_argument("--occlusion", action="store_true",
                   help="with --visibility, a cell also needs a clear line of sight past the "
                   "walls and objects")
    p.add_argument("--image-size", default=None, metavar="WxH",
                   help="each camera's image in pixels, e.g. 240x112 (default: the active "
                   "profile's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_collect)
    p = sub.add_parser("train-perception", help="train HEV-CVT on a recorded perception dataset",
                       description="Train the Herd's Eye View Cross-View Transformer to predict "
                       "the map in one frame from every agent's camera images, K and R (a pose "
                       "only with --grounding true, the ceiling). Writes config.json, "
                       "checkpoint.pt, model.pt, history.json and metrics.json to --out; "
                       "--resume continues an interrupted run.  Example: "
                       "hevbook train-perception --data data/push_block --target world --out "
                       "runs/hev_world --steps 4000")
    p.add_argument("--data", required=True, help="the dataset directory (hevbook collect --out)")
    p.add_argument("--target", choices=list(hevbook.FRAMES), default="world",
                   help="the frame to predict (default world, the Herd's Eye View)")
    p.add_argument("--out", required=True, help="the run directory")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint, with its saved "
                   "config (only --threads, --device, --max-minutes and --checkpoint-every apply)")
    p.add_argument("--steps", type=int, default=None,
                   help="optimiser steps of the whole run (default: the profile's "
                   "perception_steps)")
    p.add_argument("--batch-size", type=int, default=8, help="samples per step (default 8)")
    p.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (default 3e-3)")
    p.add_argument("--focal-alpha", default="0.75",
                   help="focal loss weight of occupied cells, or none (default 0.75)")
    p.add_argument("--backbone", default=None, help="cnn or efficientnet-b0 .. b7 (default: "
                   "the profile's perception_backbone)")
    p.add_argument("--width", type=int, default=32, help="width of the cnn backbone (default 32)")
    p.add_argument("--dim", type=int, default=128, help="model width (default 128)")
    p.add_argument("--no-rig-embedding", action="store_true",
                   help="leave out the embedding of each camera's slot in the rig")
    p.add_argument("--no-ray-embedding", action="store_true",
                   help="leave out the embedding of the pixels' ray directions (from K and R)")
    p.add_argument("--ray-centres", choices=list(RAY_CENTRES), default="receptive_field",
                   help="where a feature pixel's ray passes through its image: the centre of "
                   "its receptive field or of its grid cell (default receptive_field)")
    p.add_argument("--grounding", choices=list(GROUNDINGS), default="none",
                   help="the pose that grounds the attention: none (the paper's), estimated "
                   "(a pose head on the agent's own cameras) or true (given; default none)")
    p.add_argument("--geometry", default="bearing,range", metavar="FORMS",
                   help="with grounding, the comma-separated forms fed into the attention, of "
                   f"{','.join(GEOMETRIES)} (default bearing,range)")
    p.add_argument("--no-agent-splat", action="store_true",
                   help="with grounding, do not draw each agent's pose into the head's input")
    p.add_argument("--pose-weight", type=float, default=1.0,
                   help="weight of the pose head's loss beside the map's (default 1.0)")
    p.add_argument("--loss-cells", choices=list(LOSS_CELLS), default="all",
                   help="the cells the map's loss counts: all, or only those a live camera "
                   "sees (needs collect --visibility; default all)")
    p.add_argument("--sampler", choices=list(SAMPLERS), default="shard_grouped",
                   help="training order: a few shards at a time, or the whole dataset shuffled "
                   "in memory (default shard_grouped)")
    p.add_argument("--flip-east-west", type=float, default=0.0, metavar="P",
                   help="probability of training on a sample's east-west mirror, in [0, 1) "
                   "(default 0)")
    p.add_argument("--val-fraction", type=float, default=0.1,
                   help="share of episodes held out for validation (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="initialisation, split and order seed")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--device", default="auto",
                   help="auto (a CUDA GPU when there is one, else the CPU), cpu, cuda or cuda:N")
    p.add_argument("--checkpoint-every", type=int, default=200,
                   help="steps between checkpoints (default 200)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop after this many minutes of training (resumable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train_perception)
    p = sub.add_parser("train", help="train a team (MA-POCA, or the SB3 PPO baseline)",
                       description="Train a team on grid observations in one frame and write "
                       "config.json, checkpoint.pt and log.csv to --out (checkpoints every few "
                       "updates, on Ctrl-C and on SIGTERM); --resume continues an interrupted "
                       "run up to --steps.  Example: hevbook train --env push_block --frame "
                       "world --preset book --seed 0 --steps 2000000 --out runs/pb_world_0")
    p.add_argument("--env", required=True, choices=list(hevbook.ENV_NAMES), help="the env")
    p.add_argument("--frame", choices=list(hevbook.FRAMES), default="world",
                   help="frame of the observations and the controller (default world)")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (default 0)")
    p.add_argument("--steps", type=int, required=True, help="agent steps of the whole run")
    p.add_argument("--out", required=True, help="the run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--trainer", choices=["poca", "sb3_ppo"], default="poca",
                   help="MA-POCA (default) or the shared-parameter PPO of stable-baselines3")
    p.add_argument("--preset", default=None, help="the env preset (default: the paper's task)")
    p.add_argument("--curriculum", default=None,
                   help="presets in order, comma-separated, e.g. stage0,stage1,stage2 (MA-POCA)")
    p.add_argument("--n-envs", dest="n_envs", type=int, default=None,
                   help="env copies stepped together (default: the config's)")
    p.add_argument("--lr", type=float, default=None, help="initial learning rate")
    p.add_argument("--beta", type=float, default=None, help="initial entropy bonus (MA-POCA)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1; use 1 whenever anything else runs)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any other config field, VALUE as JSON (repeatable), e.g. --set "
                   "horizon=128 --set 'env_options={\"rotate_arena\": false}'")
    p.add_argument("--checkpoint-every", type=int, default=10,
                   help="updates between checkpoints (default 10)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)
    from .marl.evaluate import EVAL_SEED
    p = sub.add_parser("evaluate", help="evaluate trained runs beside random, constant and "
                       "scripted teams",
                       description="Play fixed evaluation episodes with each run's team and the "
                       "baselines; print success rate, episode length (timeouts at the limit), "
                       "the paper-style mean +- sd over successes, return and blocks delivered, "
                       "and across runs the IQM with a 95%% stratified-bootstrap interval.  "
                       "Example: hevbook evaluate runs/pb_world_0 runs/pb_world_1 --episodes 50")
    p.add_argument("runs", nargs="+", help="run directories (same env, frame and preset)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per policy (default 50)")
    p.add_argument("--seed", type=int, default=EVAL_SEED,
                   help=f"first evaluation seed (default {EVAL_SEED})")
    p.add_argument("--deterministic", action="store_true",
                   help="trained teams act greedily instead of sampling")
    p.add_argument("--no-baselines", action="store_true", help="skip the baselines")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("experiment", help="the grids of runs behind the paper's two tables "
                       "and the closed loop: run them, list them, summarise them",
                       description="The (env x frame x seed) grid of one kind of experiment, "
                       "resumable: with no option, run every unfinished run (--jobs at a time) "
                       "and summarise; --ray runs them as tasks on a Ray cluster instead (pip "
                       "install 'hevbook[cluster]'); --list prints one command per run for "
                       "another scheduler; --run runs one; --summary only summarises the results "
                       "there.  Examples: hevbook experiment marl --jobs 2;  hevbook experiment "
                       "marl --ray HEAD_IP:6379  (from a node of the cluster, with the cluster's "
                       "token in the file RAY_AUTH_TOKEN_PATH names; the results land in this "
                       "checkout's results/).")
    p.add_argument("kind", choices=["perception", "marl", "loop"], help="which grid")
    p.add_argument("--profile", default=None,
                   help="ci, book or paper (default: $HEVBOOK_PROFILE, else book)")
    p.add_argument("--list", action="store_true", help="print one command per run and stop")
    p.add_argument("--run", default=None, metavar="ID", help="run one run of the grid, by id")
    p.add_argument("--only", default=None, metavar="GLOB",
                   help="only runs whose id matches, e.g. 'marl/push_block/*'")
    p.add_argument("--jobs", type=int, default=None,
                   help="runs at once on this machine (default 1)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="submit each unfinished run as a task to the Ray cluster at ADDRESS "
                        "(HOST:PORT of its head; without ADDRESS: $RAY_ADDRESS, else the cluster "
                        "started last on this machine, else a new one here): a CPU a thread, a "
                        "GPU for the paper profile's perception and loop runs; results are sent "
                        "back and written here")
    p.add_argument("--retries", type=int, default=None, metavar="N",
                   help="--ray: submit a run whose worker or node died again up to N times, "
                        "resuming from its checkpoint (default 2)")
    p.add_argument("--summary", action="store_true",
                   help="only summarise the finished runs into the table")
    p.add_argument("--cost", action="store_true", help="estimate the grid's CPU-hours and stop")
    p.add_argument("--examples", action="store_true",
                   help="perception: store the qualitative predictions of finished seed-0 runs "
                        "that have none (their models must be in --work) and stop")
    p.add_argument("--work", default=None,
                   help="checkpoints and datasets (default runs/experiments/PROFILE)")
    p.add_argument("--results", default=None,
                   help="results of finished runs (default results/experiments/PROFILE)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per run (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_experiment)
    return parser


def main(argv=None) -> int:
    """Run the ``hevbook`` command line.

    Args:
        argv: the arguments after the program name (default: ``sys.argv[1:]``).

    Returns:
        The exit status: 0 on success, 2 for a user's mistake (a one-line message on stderr
        instead of a traceback), 130 when interrupted.
    """
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv
    if args.verb is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except ValueError as err:  # a user's mistake: one line, no traceback
        print(f"hevbook {args.verb}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        hint = (" (run it again with --resume to continue)"
                if args.verb in ("collect", "train-perception", "train") else
                " (run it again to continue)" if args.verb == "experiment" else "")
        print(f"hevbook {args.verb}: interrupted{hint}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
