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

    if args.what not in bench.BENCHMARKS and args.what != "all":
        print(f"hevbook bench: unknown benchmark {args.what!r}; allowed: "
              f"{list(bench.BENCHMARKS)}, or all for every one", file=sys.stderr)
        return 2
    if args.what == "all":
        return _bench_all(args)
    if args.what == "render":
        return _bench_render(args)
    steps = args.steps if args.steps is not None else get_profile().bench_steps
    if steps < 1:
        print(f"hevbook bench: --steps must be positive, got {steps}", file=sys.stderr)
        return 2
    result = bench.bench_envs(steps=steps, repeats=args.repeats, envs=args.env,
                              frames=args.frame)
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = bench.source_commit()
    if args.json:
        bench.write_json(result, args.json)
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

    options = {} if args.max_steps is None else {"max_steps": args.max_steps}
    manifest = record_dataset(args.env, args.episodes, args.out, policy=args.policy,
                              seed=args.seed, resume=args.resume,
                              samples_per_shard=args.samples_per_shard, env_options=options,
                              frame=args.frame, progress=not args.no_progress)
    state = "complete" if manifest["complete"] else "incomplete"
    print(f"collect {args.env}: {manifest['samples']} samples, {manifest['episodes_recorded']} "
          f"episodes, {len(manifest['shards'])} shards ({state}) in {args.out}")
    return 0


def _bench_render(args) -> int:
    from . import bench

    frames = args.steps if args.steps is not None else 100
    if frames < 1:
        print(f"hevbook bench: --steps must be positive, got {frames}", file=sys.stderr)
        return 2
    result = bench.bench_render(frames=frames, repeats=args.repeats, envs=args.env)
    result["command"] = "hevbook " + " ".join(args.argv)
    result["commit"] = bench.source_commit()
    if args.json:
        bench.write_json(result, args.json)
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
    result["commit"] = bench.source_commit()
    bench.write_json(result, path)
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
    p.add_argument("what", help="which benchmark: envs, render, or all (every benchmark; "
                   "its JSON goes to results/bench/all-DATE.json unless --json says where)")
    p.add_argument("--steps", type=int, default=None,
                   help="env steps per measurement (default: the profile's bench_steps for "
                   "envs, 100 rendered states for render; with all, the size of each one)")
    p.add_argument("--repeats", type=int, default=3, help="measurements per row; best is kept")
    _add_env_frame_filters(p)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.set_defaults(func=_cmd_bench)
    from .data.recorder import DEFAULT_SAMPLES_PER_SHARD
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_collect)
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
        hint = " (run it again with --resume to continue)" if args.verb == "collect" else ""
        print(f"hevbook {args.verb}: interrupted{hint}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
