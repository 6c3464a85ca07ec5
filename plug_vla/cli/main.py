"""``plug-vla``: list | show | recipes | validate | cp | train | eval | demo | data | tokenizer | serve | import.

Every subcommand turns a bad input (unknown component, recipe typo, wrong dataset key, missing
camera) into one line on stderr naming the problem and exit code 2, before any work starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

EXAMPLES = """examples:
  plug-vla demo                                   generate data, train, evaluate (README's main job)
  plug-vla list heads                             registered heads and their distributions
  plug-vla recipes                                every recipe, including plugin packages'
  plug-vla validate demo/pick head=flow           bind every argument without building weights
  plug-vla train demo/pick head=flow trainer.max_steps=200
  plug-vla eval runs/demo-pick/<time>/policy sim=mujoco episodes=20
  plug-vla eval --no-policy sim=libero suite=libero_goal task_ids=[1,8] episodes=50 cameras=false
  plug-vla eval <policy> sim=libero sim.suite=libero_all    4 suites x 10 tasks x 50 episodes
  plug-vla eval --server ws://127.0.0.1:8000 sim=libero  the policy only in `plug-vla serve`
  plug-vla cp demo/pick my_recipe.yaml            copy a recipe for editing
"""

USER_ERRORS: tuple[type[BaseException], ...] = ()


def _user_errors() -> tuple[type[BaseException], ...]:
    from plug_vla.core.config import ConfigError
    from plug_vla.core.contracts import ContractError
    from plug_vla.core.io import IntegrityError
    from plug_vla.core.registry import RegistryError
    from plug_vla.embodiments.transforms import StatsError

    errs: list[type[BaseException]] = [
        ConfigError,
        ContractError,
        RegistryError,
        StatsError,
        IntegrityError,
        FileNotFoundError,
        FileExistsError,
    ]
    try:
        from plug_vla.data.validate import DatasetError  # type: ignore[attr-defined]

        errs.append(DatasetError)
    except ImportError:
        pass
    return tuple(errs)


def _kv(items: Sequence[str]) -> dict[str, Any]:
    import yaml

    out = {}
    for it in items:
        k, eq, v = it.partition("=")
        if not eq:
            from plug_vla.core.config import ConfigError

            raise ConfigError(f"argument {it!r}: expected key=value")
        out[k] = yaml.safe_load(v)
    return out


# -- list / show / recipes ---------------------------------------------------------------------


def cmd_list(args: argparse.Namespace) -> int:
    from plug_vla.core.registry import KINDS, REGISTRIES

    kinds = [args.kind] if args.kind else list(KINDS)
    if args.kind == "recipes":
        return cmd_recipes(args)
    broken, dups = [], []
    for kind in kinds:
        reg = REGISTRIES[kind]
        if kind == "recipes":
            continue
        entries = reg.load_all()
        twice = reg.duplicates()
        dups += [(kind, n, es) for n, es in twice.items()]
        print(f"{kind}:")
        for e in entries:
            status = "" if e.error is None else f"  BROKEN: {type(e.error).__name__}: {e.error}"
            if e.name in twice:
                others = ", ".join(o.dist for o in twice[e.name] if o is not e)
                status += f"  DUPLICATE: also registered by {others} (lookups of {e.name!r} fail)"
            doc = ""
            if e.obj is not None and getattr(e.obj, "__doc__", None):
                doc = e.obj.__doc__.strip().splitlines()[0][:60]
            print(f"  {e.name:<20} {e.dist + ' ' + e.version:<28} {doc}{status}")
            if e.error is not None:
                broken.append((kind, e))
        if not entries:
            print("  (none)")
    if broken or dups:
        print(
            f"\n{len(broken)} broken plugin(s), {len(dups)} duplicate name(s) reported above; everything "
            "else works.",
            file=sys.stderr,
        )
        from plug_vla.core.registry import strict_mode

        if strict_mode() and broken:
            k, e = broken[0]
            print(
                f"error: strict plugin mode: {k} {e.name!r} from {e.dist} failed: {e.error}", file=sys.stderr
            )
            return 2
        if strict_mode():
            k, n, es = dups[0]
            print(
                f"error: strict plugin mode: {k} {n!r} is registered by {' and '.join(e.dist for e in es)}",
                file=sys.stderr,
            )
            return 2
    return 0


def cmd_recipes(args: argparse.Namespace) -> int:
    from plug_vla.compose.recipes import list_recipes

    for r in list_recipes():
        print(f"  {r.name:<28} {r.dist:<16} {r.summary}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from plug_vla.core.registry import REGISTRIES

    if args.kind == "policy":  # parameter counts by part, the architecture built on the meta device
        from plug_vla.compose.params import format_counts, policy_part_counts

        print(f"{args.name}: parameters by part (built on the meta device; no weights read)")
        print(format_counts(policy_part_counts(args.name)))
        return 0
    kind = args.kind if args.kind.endswith("s") else args.kind + "s"
    reg = REGISTRIES[kind]
    cls = reg.get(args.name)
    e = reg.entry(args.name)
    print(f"{args.name}  ({kind[:-1]}, {e.dist} {e.version}, {e.value})")
    if cls.__doc__:
        print("  " + cls.__doc__.strip().splitlines()[0])
    cfg = getattr(cls, "Config", None)
    if cfg is not None and dataclasses.is_dataclass(cfg):
        print(f"config {cfg.__name__}:")
        for f in dataclasses.fields(cfg):
            default = (
                f.default
                if f.default is not dataclasses.MISSING
                else (f.default_factory() if f.default_factory is not dataclasses.MISSING else "<required>")
            )  # type: ignore[misc]
            print(f"  {f.name:<24} = {default!r}")
    module = sys.modules[cls.__module__]
    presets = getattr(module, "PRESETS", None)
    if presets:
        print("presets: " + ", ".join(presets))
    counts = getattr(module, "preset_param_counts", None)
    if kind == "backbones" and callable(counts):
        print(f"{'preset':<28} {'params (meta build)':>20} {'published':>16} {'diff':>7}  source")
        for name, (built, published, source) in counts().items():
            diff = 100.0 * (built - published) / published if published else float("nan")
            print(f"{name:<28} {built:>20,} {published:>16,} {diff:>6.2f}%  {source}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.training.validate import validate_recipe

    cfg = resolve(compose_recipe(args.recipe, args.overrides))
    for line in validate_recipe(cfg):
        print(line)
    print(f"recipe {args.recipe}: valid")
    return 0


def cmd_cp(args: argparse.Namespace) -> int:
    from plug_vla.compose.recipes import copy_recipe

    dest = copy_recipe(args.recipe, Path(args.dest))
    print(f"copied {args.recipe} -> {dest}  (train it with: plug-vla train {dest})")
    return 0


# -- train / eval / demo -------------------------------------------------------------------------


def cmd_train(args: argparse.Namespace) -> int:
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.training.train import train

    cfg = resolve(compose_recipe(args.recipe, args.overrides))
    result = train(cfg, command=["plug-vla", "train", args.recipe, *args.overrides])
    print(json.dumps(result, indent=1))
    return 0


EVAL_KEYS = {"sim", "episodes", "workers", "seed", "out", "replan_every", "video", "actors", "task"}


def _embodiment_name(policy: Any) -> str:
    """The registry name of the embodiment a policy (local, or a server's metadata) was trained for."""
    sel = getattr(policy.embodiment, "selected", None)
    if sel is not None:
        return str(sel.name)
    return str((getattr(policy, "metadata", None) or {}).get("embodiment") or policy.embodiment.name)


def cmd_eval(args: argparse.Namespace) -> int:
    from plug_vla.core.config import ConfigError
    from plug_vla.evaluation.evaluate import (
        checkpoint_label,
        default_out_dir,
        eval_episodes,
        format_suite_table,
        format_table,
        make_sim,
        plan_jobs,
        results_dir,
        run_jobs,
        save_records,
        sim_suites,
        success_table,
        suite_table,
    )

    overrides = list(args.overrides)
    first = args.policy_dir
    if first is not None and (args.no_policy or "=" in first):  # a key=value in the optional positional
        overrides.insert(0, first)
        first = None
    if args.no_policy and args.server:
        raise ConfigError("eval: --no-policy runs the expert / zero actors only; --server needs a policy")
    if first is None and not (args.no_policy or args.server):
        raise ConfigError(
            "eval: give a policy directory, --server URL (a running plug-vla serve), or --no-policy for "
            "the expert / zero actors only"
        )
    policy_dir = None
    if first is not None:  # a policy directory, a training checkpoint or a run directory
        from plug_vla.evaluation.lerobot_policy import eval_policy_path

        policy_dir, how = eval_policy_path(first)
        if how:
            print(f"policy: {how}")
    kv = _kv(overrides)
    # chunking.mode=ensemble chunking.execute=1 ...: plug_vla.heads.chunking.ChunkExecution's fields
    chunk_node = {k.removeprefix("chunking."): v for k, v in kv.items() if k.startswith("chunking.")}
    kv = {k: v for k, v in kv.items() if not k.startswith("chunking.")}
    # accel.mode=off accel.kernels=torch ...: plug_vla.accel.config.AccelConfig's fields, over the recipe's
    accel_node = {k.removeprefix("accel."): v for k, v in kv.items() if k.startswith("accel.")}
    kv = {k: v for k, v in kv.items() if not k.startswith("accel.")}
    from plug_vla.accel.config import accel_config

    accel_config(None, accel_node)  # a bad accel key fails before the policy loads
    if accel_node and policy_dir is None:
        raise ConfigError("accel.*: the policy runs in `plug-vla serve`; give it --accel KEY=VALUE there")
    sim_node: dict[str, Any] = {}
    opts = {k: v for k, v in kv.items() if k in EVAL_KEYS}
    for k, v in kv.items():
        if k not in EVAL_KEYS:
            sim_node[k.removeprefix("sim.")] = v
    policy = None  # the policy loaded here (never with --server alone: no weights in this process)
    if policy_dir is not None:
        from plug_vla.evaluation.lerobot_policy import load_eval_policy

        policy = load_eval_policy(policy_dir)  # a plug_vla or a lerobot (ACT, Diffusion) policy directory
        from plug_vla.accel.generic import accelerate

        if accelerate(policy, accel_node) is not None and int(opts.get("workers", 0)) > 0:
            print("accel: applies in this process; workers=N load their own eager copy of the policy")
    remote = None
    if args.server:
        from plug_vla.serve.client import RemotePolicy

        if policy is not None:  # the local embodiment checked against the server's metadata
            remote = RemotePolicy(args.server, embodiment=policy.embodiment, horizon=policy.head.horizon)
        else:  # everything the client needs from the server's metadata
            remote = RemotePolicy(args.server)
            remote.require_description()
    acting = remote if remote is not None else policy
    meta = getattr(policy, "meta", None)
    recipe = (meta.recipe if meta is not None else None) or (remote.recipe if remote is not None else {})
    recipe_sim = dict(recipe.get("sim") or {})
    name = opts.get("sim") or recipe_sim.get("name")
    if not name:
        raise ConfigError("sim: which simulator? (sim=<name>; see plug-vla list sims)")
    actors = opts.get("actors", "policy" if acting is not None else "expert,zero")
    actors = actors.split(",") if isinstance(actors, str) else list(actors)
    if acting is None and (bad := [a for a in actors if a not in ("expert", "zero")]):
        raise ConfigError(f"actors {bad} need a policy directory; --no-policy runs expert and zero only")
    base = recipe_sim if recipe_sim.get("name") == name else {}
    sim_node = {**{k: v for k, v in base.items() if k != "name"}, **sim_node, "name": name}
    plans = []  # (sim node, task indices, per-task episodes, suite) per suite of sim.suite=[...]
    protocol, open_loop = None, False
    for node in sim_suites(sim_node):
        env = make_sim(node)  # validates each suite's sim config before any episode
        if acting is not None and hasattr(acting, "check_sim"):
            acting.check_sim(env)  # a lerobot policy: its input keys against the sim's observation keys
        elif acting is not None and env.embodiment != _embodiment_name(acting):
            raise ConfigError(
                f"sim {name!r} emits embodiment {env.embodiment!r} observations, but the policy was trained "
                f"for {_embodiment_name(acting)!r}"
            )
        protocol = getattr(env, "protocol", None)  # LIBERO's client protocol (plug_vla/sims/libero.py)
        if acting is not None and protocol is not None and protocol.policy_image_size is not None:
            s = protocol.policy_image_size
            bad = [c.name for c in acting.embodiment.cameras() if tuple(c.shape[1:]) != (s, s)]
            if bad:
                raise ConfigError(
                    f"sim.protocol={protocol.name} hands the policy {s} x {s} frames, but its cameras {bad} "
                    f"declare {[list(c.shape) for c in acting.embodiment.cameras() if c.name in bad]}: set "
                    f"embodiment image_shapes to {s} (a StarVLA import does) or use sim.protocol=plug_vla"
                )
        open_loop = bool(getattr(env, "open_loop_chunks", False))
        per_task = bool(getattr(env, "episodes_per_task", False))
        plans.append((node, [t.index for t in env.tasks()], per_task, getattr(env, "suite_name", None)))
        env.close()
    if open_loop and chunk_node:
        raise ConfigError(
            f"chunking.*: sim.protocol={protocol.name if protocol else '?'} executes each chunk whole "
            "(one request per chunk); drop the chunking options, or use sim.protocol=plug_vla"
        )
    if open_loop and "replan_every" in opts:
        raise ConfigError(
            f"replan_every: sim.protocol={protocol.name if protocol else '?'} executes each chunk whole "
            "(one request per chunk); drop replan_every, or use sim.protocol=plug_vla"
        )
    recipe_eval = dict(recipe.get("eval") or {}) if acting is not None else {}
    episodes, episodes_src = eval_episodes(opts.get("episodes"), recipe_eval, name)
    seed0 = int(opts.get("seed", 1_000_000))
    out = Path(opts.get("out") or default_out_dir(policy_dir, name))
    label = checkpoint_label(policy_dir) if policy_dir is not None else "no_policy"
    if remote is not None and policy_dir is None:
        label = remote.checkpoint
    video = opts.get("video", True)
    per_task_any = any(p[2] for p in plans)
    n_video = (1 if per_task_any else 3) if video is True else int(video or 0)
    from plug_vla.heads.chunking import ChunkExecution

    # the interval the recipe trained for and evaluated with (eval.replan_every), not the whole chunk
    replan = opts.get("replan_every", recipe_eval.get("replan_every"))
    chunking = ChunkExecution.from_options(
        {**(recipe_eval.get("chunking") or {}), **chunk_node}, int(replan) if replan else None
    )
    if open_loop:  # the sim's client protocol wins over the recipe's eval section: whole chunks
        chunking = ChunkExecution.from_options({}, None)
    if acting is not None:
        src = (
            f"sim.protocol={protocol.name}"
            if open_loop and protocol is not None
            else "chunking.*="
            if chunk_node
            else "replan_every="
            if "replan_every" in opts
            else "the recipe's eval.chunking"
            if recipe_eval.get("chunking")
            else "the recipe's eval.replan_every"
            if recipe_eval.get("replan_every")
            else "the default"
        )
        print(f"{chunking.describe(acting.head.horizon)} ({src})")
    print(f"{episodes} episodes{' per task' if per_task_any else ''} ({episodes_src})")
    recs, dirs = [], []
    for node, tasks, per_task, suite in plans:
        where = results_dir(out, suite, label)
        only = opts.get("task")
        jobs = plan_jobs(
            tasks, actors, episodes, where, per_task=per_task, seed0=seed0,
            only_task=None if only is None else int(only), n_video=n_video,
        )  # fmt: skip
        if remote is not None:
            part = run_jobs(jobs, node, policy=remote, workers=0, chunking=chunking, desc=suite or "eval")
        else:
            workers = int(opts.get("workers", 0))
            part = run_jobs(
                jobs, node, policy=policy, policy_dir=policy_dir, workers=workers, chunking=chunking,
                desc=suite or "eval",
            )  # fmt: skip
        save_records(part, where)
        recs += part
        dirs.append(where)
    if remote is not None:
        remote.close()
    if any(r.suite for r in recs):
        print(format_suite_table(suite_table(recs)))
    else:
        print(format_table(success_table(recs)))
    for where in dirs:
        print(f"records and videos: {where}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from plug_vla.cli.demo import DemoConfig, run_demo

    cfg = DemoConfig(
        out=args.out,
        episodes=args.episodes,
        eval_episodes=args.eval_episodes,
        eval_steps=args.eval_steps,
        workers=args.workers,
        overrides=args.overrides,
        reuse_dataset=not args.fresh,
    )
    summary = run_demo(cfg)
    return 0 if summary["policy_dir"] else 1


# -- parser ------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="plug-vla",
        description="Compose, train, evaluate and serve Vision-Language-Action policies from registered components.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--strict-plugins", action="store_true", help="fail if any installed plugin is broken")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging and full tracebacks")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND")

    s = sub.add_parser("list", help="registered components and the distribution each came from")
    s.add_argument("kind", nargs="?", choices=["backbones", "heads", "embodiments", "sims", "recipes"])
    s.set_defaults(fn=cmd_list)

    s = sub.add_parser(
        "show",
        help="a component's config fields, presets and (backbones) parameter counts; "
        "`show policy <dir>`: a policy's parameters by part",
    )
    s.add_argument("kind", help="backbone | head | embodiment | sim | policy")
    s.add_argument("name", help="the component's registered name, or a policy directory for `policy`")
    s.set_defaults(fn=cmd_show)

    s = sub.add_parser("recipes", help="every recipe, including plugin packages' (plug_vla.recipes)")
    s.set_defaults(fn=cmd_recipes)

    s = sub.add_parser("validate", help="resolve a recipe and bind every argument, building no weights")
    s.add_argument("recipe")
    s.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. head=flow head.steps=5")
    s.set_defaults(fn=cmd_validate)

    s = sub.add_parser("cp", help="copy a recipe for editing")
    s.add_argument("recipe")
    s.add_argument("dest")
    s.set_defaults(fn=cmd_cp)

    s = sub.add_parser(
        "train", help="train a recipe with Lightning (run dir: logs, checkpoints, config, policy)"
    )
    s.add_argument("recipe", help="recipe name (plug-vla recipes) or path to a recipe .yaml")
    s.add_argument(
        "overrides", nargs="*", help="backbone=<name> head=<name> embodiment=<name> key.sub=value ..."
    )
    s.set_defaults(fn=cmd_train)

    s = sub.add_parser("eval", help="closed-loop evaluation of a policy directory in a simulator")
    s.add_argument(
        "policy_dir",
        nargs="?",
        help="a policy directory, a training checkpoint (<run>/checkpoints/stepN) or a run directory "
        "(its final policy/, else its latest verified checkpoint); leave out with --no-policy or --server",
    )
    s.add_argument(
        "overrides",
        nargs="*",
        help="sim=<name> episodes=N workers=N seed=N out=DIR actors=policy,expert,zero task=I video=N; "
        "other key=value pairs configure the sim (e.g. suite=libero_goal task_ids=[1,8]). "
        "Sims with official episodes (LIBERO) run N episodes of every task (default: the recipe's "
        "eval.episodes, else the protocol's 50); sim.suite=[libero_goal,libero_10] or libero_all runs "
        "several suites, each into OUT/<suite>/<checkpoint>/, and prints their mean.",
    )
    s.add_argument(
        "--no-policy",
        action="store_true",
        help="evaluate only the scripted expert and the zero-action baseline (actors=expert,zero)",
    )
    s.add_argument(
        "--server",
        default=None,
        help="ws://host:port of a running `plug-vla serve`: the policy runs there. Without a policy "
        "directory, cameras, state, action dims, chunk size and the recipe's sim / eval sections come "
        "from the server's metadata (no weights in this process)",
    )
    s.set_defaults(fn=cmd_eval)

    from plug_vla.cli.demo import DemoConfig  # light: the heavy imports live inside run_demo

    s = sub.add_parser(
        "demo", help="README's main job: record expert data in MuJoCo, train, evaluate, report"
    )
    s.add_argument("--out", default="outputs/demo")
    s.add_argument(
        "--episodes",
        type=int,
        default=DemoConfig.episodes,
        help="expert episodes to record, each scene once per instruction (default %(default)s)",
    )
    s.add_argument("--eval-episodes", type=int, default=50, help="held-out evaluation episodes per actor")
    s.add_argument(
        "--eval-steps",
        type=int,
        default=None,
        help="control steps per evaluation episode (default: the recipe's sim.max_steps; recording keeps it)",
    )
    s.add_argument(
        "--workers",
        type=int,
        default=2,
        help="processes for recording and evaluation (0: all in this process)",
    )
    s.add_argument("--fresh", action="store_true", help="re-record the dataset even if one exists")
    s.add_argument(
        "overrides",
        nargs="*",
        help="recipe overrides, e.g. head=flow trainer.max_steps=500; a quick look: backbone.preset=tiny "
        "trainer.max_steps=2 data.batch_size=8 with --episodes 4 --eval-episodes 1 --eval-steps 12 --workers 0",
    )
    s.set_defaults(fn=cmd_demo)

    for extra in _extra_commands():
        extra(sub)
    return p


def _extra_commands() -> list[Any]:
    """Subcommands living beside their feature (data tools, tokenizer, server, importers)."""
    out = []
    for mod, attr in (
        ("plug_vla.cli.data", "add_parser"),
        ("plug_vla.cli.tokenizer", "add_parser"),
        ("plug_vla.serve.cli", "add_parser"),
        ("plug_vla.cli.export", "add_parser"),
        ("plug_vla.importers.cli", "add_parser"),
        ("plug_vla.evaluation.predict", "add_parser"),
        ("plug_vla.evaluation.report", "add_parser"),
        ("plug_vla.cli.chat", "add_parser"),
        ("plug_vla.evaluation.replay", "add_parser"),
    ):
        try:
            m = __import__(mod, fromlist=[attr])
        except ImportError:
            continue
        out.append(getattr(m, attr))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.strict_plugins:
        os.environ["PLUG_VLA_STRICT_PLUGINS"] = "1"
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    if not getattr(args, "fn", None):
        parser.print_help()
        return 0
    try:
        from plug_vla.core.registry import check_plugins, strict_mode

        if strict_mode() and args.fn is not cmd_list:  # list reports them all, then fails
            check_plugins()
        return int(args.fn(args) or 0)
    except KeyboardInterrupt as e:  # train's TrainingInterrupted names the step and the resume command
        print(str(e) or "interrupted", file=sys.stderr)
        return 130
    except _user_errors() as e:
        if args.verbose:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
