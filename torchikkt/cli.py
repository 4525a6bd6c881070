"""The ``torchikkt`` command line: fit, plan, make-demos, view, bench.

Only this module prints and exits. Library errors (:class:`IKKTError`) and OS errors on the
user's paths become one line on stderr, ``torchikkt CMD: error: ...``, and exit status 2
(argparse's own usage errors are 2 too); Ctrl-C is 130. Set ``TORCHIKKT_TRACEBACK=1`` to
see the traceback instead. Other exceptions are bugs and keep their traceback (status 1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .errors import ConfigError, IKKTError, one_line_error


def _check_json(path: str | None) -> None:
    """Check a ``--json`` destination before the work (a bench or reproduction can be long)."""
    if path:
        from .io import check_output_file

        check_output_file(path)


def _write_json(path: str | None, payload) -> None:
    if path:
        from .io import atomic_write_text

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(payload, indent=2) + "\n")
        print(f"wrote {path}")


def cmd_fit(args) -> None:
    from .config import load_recipe
    from .pipeline import run_fit

    if args.extra:
        ckpt = any(a.startswith("--ckpt_path") for a in args.extra)
        raise ConfigError(
            f"unknown arguments {args.extra}: "
            + (
                f"--ckpt_path resumes Lightning recipes (with model/data/trainer sections); "
                f"{args.config} is an exact-fit recipe, which has no checkpoints: drop it"
                if ckpt
                else "Lightning flags apply to Lightning recipes only; see torchikkt fit -h"
            )
        )
    recipe = load_recipe(args.config)
    run = run_fit(recipe, Path(args.output) if args.output else None, force=args.force)
    print(run.result.table())
    from ._clock import startup_seconds

    if startup_seconds() > 0:
        print(
            f"one-time start-up (torch.func's first use): {startup_seconds():.2f} s, "
            f"not in the fit's time"
        )
    if run.report["truth_rel_error"] is not None:
        print(f"relative error to the hidden weights: {run.report['truth_rel_error']:.3e}")
    if run.report["identifiability"] is not None:
        ident = run.report["identifiability"]
        free = ", ".join(f"{k} ({v})" for k, v in ident["free_features"].items())
        print(
            "identifiability: every weight is determined by the demos"
            if ident["identifiable"]
            else f"identifiability: {ident['nullity']} weight direction(s) left free by the "
            f"demos, moving the slots of {free}"
        )
    if "constraint_parameters" in run.report:
        learned = run.report["constraint_parameters"]
        theta = ", ".join(f"{k} = {v:.10g}" for k, v in learned["theta"].items())
        print(f"constraint parameters (fitted with the weights): {theta}")
        ident = learned["identifiability"]
        if not ident["identifiable"]:
            monomials = ident["determined_monomials"]
            print(
                f"  {ident['nullity']} combination(s) not determined by the demos"
                + (f"; determined: {', '.join(monomials)}" if monomials else "")
            )
    for k, v in run.files.items():
        print(f"{k:>7}: {v}")


def cmd_train(args) -> None:
    # main() hands Lightning recipes to Lightning before this; what is left is not one
    from .config import load_recipe

    load_recipe(args.config)  # a missing file, bad YAML or a bad recipe says so first
    raise ConfigError(
        f"{args.config} is an exact-fit recipe (no model/data/trainer sections): "
        f"`torchikkt train` runs Lightning recipes; fit this one with "
        f"`torchikkt fit --config {args.config}`"
    )


def cmd_make_demos(args) -> None:
    from .config import load_recipe
    from .pipeline import demos_path, run_make_demos

    recipe = load_recipe(args.config)
    output = Path(args.output) if args.output else None
    demos = run_make_demos(recipe, output, force=args.force)
    print(f"planned {demos.D} demos (T={demos.T}, n={demos.n}, p={demos.p})")
    print(f"wrote {demos_path(recipe, output)}")


def cmd_plan(args) -> None:
    from .config import load_recipe
    from .pipeline import run_plan

    recipe = load_recipe(args.config)
    report = run_plan(
        recipe,
        Path(args.cost) if args.cost else None,
        Path(args.output) if args.output else None,
        force=args.force,
    )
    from .tables import print_rows

    print_rows(
        report["scenes"],
        ["scene", "status", "iterations", "objective", "violation", "stationarity"],
    )
    for k, v in report["files"].items():
        print(f"{k:>12}: {v}")


def _options(args, registry: dict, what: str, name: str) -> dict:
    """The registered entry's command-line options that were given (others are refused)."""
    options = {}
    for key in ("shapes", "seeds", "tasks", "compile", "suite", "device", "batch"):
        value = getattr(args, key, None)
        if value is None or value is False:
            continue
        if key not in registry[name].options:
            takers = ", ".join(n for n, e in registry.items() if key in e.options)
            raise ConfigError(
                f"--{key} applies to {what}s that take {key} ({takers}), not {name!r}"
            )
        options[key] = tuple(value) if key == "tasks" else value
    return options


def cmd_bench(args) -> None:
    # each bench module registers its benchmark (torchikkt.bench.registry)
    from .bench.registry import benchmarks, get_benchmark

    if args.what == "list":
        for name, bench in benchmarks().items():
            print(f"{name:<14} {bench.summary}")
        return
    bench = get_benchmark(args.what)
    options = _options(args, benchmarks(), "benchmark", args.what)
    _check_json(args.json)
    rows = bench.run(**options)
    _write_json(args.json, rows)


def cmd_reproduce(args) -> None:
    # each experiment module registers its experiment (torchikkt.experiments.registry)
    from .experiments.registry import experiments, get_experiment

    if args.name == "list":
        for name, exp in experiments().items():
            print(f"{name:<14} {exp.summary}")
        return
    from .io import check_output_dir

    exp = get_experiment(args.name)
    options = _options(args, experiments(), "experiment", args.name)
    _check_json(args.json)
    out = args.output or f"runs/reproduce/{args.name}"
    check_output_dir(out)
    from .progress import planning

    # a bar on a terminal: the plan in progress (scenes done, violation, stationarity)
    with planning(f"reproduce {args.name}"):
        exp.run(json_path=args.json, out_dir=out, quick=args.quick, **options)


def _episodes_arg(text: str | None) -> str | list[int] | None:
    """``--episodes``: ``0,3,5`` (a list), or ``START:STOP`` / a split name as given."""
    if text is None or not all(part.strip().isdigit() for part in text.split(",")):
        return text
    return [int(v) for v in text.split(",")]


def cmd_data_inspect(args) -> None:
    from .data import inspect_file

    report = inspect_file(
        args.file,
        state_key=args.state_key,
        y_key=args.y_key,
        time_key=args.time_key,
        filter_key=args.filter_key,
        scene_keys=args.scene_key,
        episodes=_episodes_arg(args.episodes),
    )
    print(report.format())
    if not report.ok:
        raise SystemExit(2)


def cmd_data_convert(args) -> None:
    from .data import is_plan_file, load_demos, read_plan, save_demos
    from .errors import OutputPathError

    dest = Path(args.dest)
    if dest.exists() and not args.force and (dest.is_file() or any(dest.iterdir())):
        raise OutputPathError(f"{dest} exists; pass --force to replace it")
    dt = None if args.fps is None else 1.0 / args.fps
    if is_plan_file(args.source):
        demos = read_plan(args.source, dt=dt)
    else:
        read = {
            "T": args.T,
            "state_key": args.state_key,
            "scene_keys": args.scene_key,
            "episodes": _episodes_arg(args.episodes),
        }
        demos = load_demos(args.source, **{k: v for k, v in read.items() if v is not None})
        if dt is not None:
            demos = demos._replace(dt=dt)
    options: dict = {}
    if args.to == "lerobot" and demos.dt is None:
        raise ConfigError(
            f"{args.source} records no time step (plans never do): pass --fps, the frames per "
            "second of the motions (1 / the recipe's dt)"
        )
    if args.to == "lerobot":
        options = {"overwrite": args.force, "task": args.task, "robot_type": args.robot_type}
    files = save_demos(demos, dest, format=args.to, **options)
    where = dest if args.to in ("lerobot", "csv") or len(files) != 1 else files[0]
    print(f"wrote {demos.D} demos (T = {demos.T}, n = {demos.n}, p = {demos.p}) to {where}")


def cmd_recipes_list(args) -> None:
    from .resources import recipe_dir, shipped_recipes

    recipes = shipped_recipes()
    width = max((len(r.name) for r in recipes), default=4)
    print(f"shipped recipes ({recipe_dir()}):")
    for r in recipes:
        print(f"  {r.name:<{width}}  {r.kind:<9}  {r.summary}")
    print("copy one with: torchikkt recipes copy NAME [DEST]")


def cmd_recipes_copy(args) -> None:
    from .resources import copy_recipe, find_recipe

    written = copy_recipe(args.name, args.dest, overwrite=args.force)
    for path in written:
        print(f"wrote {path}")
    recipe = find_recipe(args.name)
    where = f"cd {args.dest} && " if args.dest not in (".", "") else ""
    print(f"run it with: {where}torchikkt fit --config {written[0].name}")
    if recipe.kind == "exact":
        print(f"then plan:   {where}torchikkt plan --config {written[0].name}")


def cmd_view(args) -> None:
    from .viz.runs import view_path, write_view

    source = view_path(args.path, config=args.config, robot=args.robot, urdf=args.urdf)
    if args.serve:
        import time

        from .viz.live import serve

        vis = serve(source.view, open_browser=args.open)
        print(f"live at {vis.url()} (Ctrl-C stops)", flush=True)
        while True:
            time.sleep(3600)
    from .io import check_output_file

    out = Path(args.output) if args.output else source.default_output
    check_output_file(out)
    written = write_view(source.view, out)
    if written is None:
        n = source.view.tracks[0].x.shape[1]
        raise ConfigError(
            f"{args.path}: nothing to draw: the state (n={n}) has no robot and is not 2-D"
        )
    print(f"wrote {written}")
    if args.open:
        import webbrowser

        webbrowser.open(written.resolve().as_uri())


def _version() -> str:
    from . import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchikkt",
        description="Inverse KKT: learn trajectory costs from demonstrations, plan with them.",
    )
    parser.add_argument("--version", action="version", version=f"torchikkt {_version()}")
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (they show only on a terminal anyway); anywhere on the line, "
        "and TORCHIKKT_QUIET=1 does the same",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "fit",
        help="fit the cost weights of a recipe to its demos",
        description="Fit a recipe's cost to its demos. An exact-fit recipe writes cost.npz, "
        "report.json and weights.png; a LightningCLI recipe (top-level model/data/trainer) "
        "trains, and takes any Lightning flag (--trainer.max_epochs 5, --ckpt_path FILE).",
    )
    p.add_argument("--config", required=True, help="recipe YAML (recipes/NAME.yaml)")
    p.add_argument(
        "--output",
        help="output directory (default: the recipe's output, runs/NAME; for a Lightning "
        "recipe the run folder itself instead of runs/NAME/version_k)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace the results of an earlier fit in the output folder (and files there "
        "that torchikkt did not make); without it such a rerun is refused",
    )
    p.set_defaults(func=cmd_fit)
    p = sub.add_parser(
        "train",
        help="train a Lightning recipe (the same as fit with a model/data/trainer recipe)",
        description="Train a LightningCLI recipe (top-level model/data/trainer): the same run "
        "as `torchikkt fit --config RECIPE`, with any Lightning flag (--trainer.max_epochs 5, "
        "--ckpt_path FILE). Exact-fit recipes are fitted by `torchikkt fit`.",
    )
    p.add_argument("--config", required=True, help="LightningCLI recipe YAML")
    p.add_argument("--output", help="the run folder (default runs/NAME/version_k)")
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("plan", help="plan the recipe's scenes with the fitted cost")
    p.add_argument("--config", required=True, help="exact-fit recipe YAML with a scenes section")
    p.add_argument("--cost", help="fitted cost.npz (default: OUTPUT/cost.npz)")
    p.add_argument(
        "--output",
        help="directory of plan.npz, plan.json, plan.png and of the default cost.npz "
        "(default: the recipe's output, runs/NAME)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an earlier plan in the output folder (and plan files torchikkt did not "
        "make); without it such a rerun is refused",
    )
    p.set_defaults(func=cmd_plan)
    p = sub.add_parser("make-demos", help="plan demos with the recipe's hidden 'truth' weights")
    p.add_argument(
        "--config", required=True, help="recipe YAML with truth, demo_scenes, horizon, state_dim"
    )
    p.add_argument("--output", help="demo file (default: the recipe's demos path)")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing demo file that make-demos did not make (or that was edited)",
    )
    p.set_defaults(func=cmd_make_demos)
    p = sub.add_parser("bench", help="benchmarks that print measured figures")
    p.add_argument(
        "what",
        help="the benchmark: fit (exact-fit time and memory), plan (planner vs CasADi + "
        "IPOPT), kinematics (FK and feature Jacobians of the shipped arm), fk (robot terms, "
        "analytic derivatives vs torch.func), or `list` to describe the registered ones",
    )
    p.add_argument("--json", help="write the rows to this JSON file")
    p.add_argument(
        "--compile", action="store_true", help="fk: also time torch.compile of the analytic terms"
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="plan: instead of the timing table, compare the local minima of ours and IPOPT "
        "on the FK task (T = 30 and 50, this many seeds x 8 scenes) and count the scenes "
        "where ours is worse",
    )
    p.add_argument(
        "--suite",
        default=None,
        help="plan: default (the IPOPT table), fk (drawn FK scenes on iiwa7/Panda/UR5e vs "
        "IPOPT and FATROP), convex (the arm QP vs PIQP, OSQP, ProxSuite, Clarabel, HPIPM) "
        "or all",
    )
    p.add_argument(
        "--device",
        default=None,
        help="plan: one row of --batch drawn FK scenes planned in one call on this torch "
        "device (cuda, cpu), checked against IPOPT",
    )
    p.add_argument(
        "--batch", type=int, default=None, help="plan --device: the number of scenes (1024)"
    )
    p.set_defaults(func=cmd_bench)
    p = sub.add_parser("reproduce", help="reproduce an experiment of the paper (or LASA)")
    p.add_argument(
        "name",
        help="the experiment: point2d, time-profile, noise, box-slide, door, drawer, lasa, "
        "pdp-arm, transfer, or `list` to describe the registered ones",
    )
    p.add_argument("--json", help="write the table rows to this JSON file")
    p.add_argument("--output", help="directory of figures (default runs/reproduce/NAME)")
    p.add_argument("--quick", action="store_true", help="a small fast version")
    p.add_argument(
        "--shapes",
        nargs="*",
        metavar="SHAPE",
        help="lasa only: LASA shapes to run, e.g. Angle Sine, or `all` (default: all 30, "
        "torchikkt.data.LASA_SHAPES)",
    )
    p.add_argument(
        "--seeds",
        nargs="*",
        type=int,
        metavar="SEED",
        help="lasa only: seeds of the train/test splits (default: 0 1 2)",
    )
    p.add_argument(
        "--tasks",
        nargs="*",
        metavar="TASK",
        help="noise only: tasks to run, of time-profile, contact-reach, box-slide (default all)",
    )
    p.set_defaults(func=cmd_reproduce)
    p = sub.add_parser("recipes", help="the recipes that ship with torchikkt")
    rsub = p.add_subparsers(dest="recipes_command", required=True)
    q = rsub.add_parser("list", help="list the shipped recipes (name, kind, what it shows)")
    q.set_defaults(func=cmd_recipes_list)
    q = rsub.add_parser(
        "copy", help="copy a shipped recipe and the demo data it reads into a folder"
    )
    q.add_argument("name", help="a shipped recipe (see `torchikkt recipes list`)")
    q.add_argument(
        "dest",
        nargs="?",
        default=".",
        help="target folder (default: the current one); the recipe goes to DEST/NAME.yaml, "
        "its data to DEST/data/...",
    )
    q.add_argument("--force", action="store_true", help="overwrite files that exist")
    q.set_defaults(func=cmd_recipes_copy)
    p = sub.add_parser(
        "view",
        help="draw a run's robot, demos, plans, scene and multipliers (3-D page or 2-D plot)",
        description="Write one self-contained HTML page (opens offline) of a run folder of "
        "`torchikkt fit` / `plan` (the recipe's demos ghosted, the plans of plan.npz on a time "
        "slider, the scene's targets and planes, active constraints, multipliers) or of a demo "
        "file; robots get the 3-D viewer, 2-D states an interactive plot.",
    )
    p.add_argument("path", help="a run folder (runs/NAME) or a demo file (.npz, .csv, .h5)")
    p.add_argument(
        "--config",
        help="the recipe (default for a run folder: NAME.yaml or recipes/NAME.yaml here, "
        "else the shipped recipe NAME that its report names)",
    )
    p.add_argument("--robot", help="a demo file without a recipe: a shipped robot model")
    p.add_argument("--urdf", help="a demo file without a recipe: a URDF file")
    p.add_argument(
        "--output", help="the page (default RUN/view.html, or ./STEM.html for a demo file)"
    )
    p.add_argument("--open", action="store_true", help="open the page in the web browser")
    p.add_argument(
        "--serve", action="store_true", help="show it live in MeshCat's server instead (Ctrl-C)"
    )
    p.set_defaults(func=cmd_view)
    p = sub.add_parser("data", help="demonstration files")
    dsub = p.add_subparsers(dest="data_command", required=True)
    q = dsub.add_parser("inspect", help="print what a demo file holds and what is wrong")
    q.add_argument(
        "file", help="demo file: .npz, .csv (or a folder of them), .h5/.hdf5, a LeRobot folder"
    )
    q.add_argument(
        "--state-key",
        help="HDF5: dataset(s) of the state under data/demo_N/; LeRobot: the state feature "
        "(default observation.state)",
    )
    q.add_argument("--y-key", help="HDF5: dataset of the scene parameters")
    q.add_argument("--time-key", help="HDF5: dataset of the time stamps")
    q.add_argument("--filter-key", help="HDF5: mask/<key> listing the demos to read")
    q.add_argument(
        "--scene-key",
        action="append",
        help="LeRobot: a feature of the scene vector (KEY, KEY@last, KEY@const); repeatable",
    )
    q.add_argument(
        "--episodes", help="LeRobot: episodes to read: 0,3,5 or START:STOP or a split name"
    )
    q.set_defaults(func=cmd_data_inspect)
    q = dsub.add_parser(
        "convert",
        help="write demos (any format) or the plans of `torchikkt plan` (plan.npz) in another "
        "format, e.g. as a LeRobot dataset",
    )
    q.add_argument("source", help="demo file or folder, or a plan.npz of `torchikkt plan`")
    q.add_argument("dest", help="file (.npz, .h5) or folder (CSV files, a LeRobot dataset)")
    q.add_argument(
        "--to",
        choices=["npz", "csv", "hdf5", "lerobot"],
        help="format written (default: from the suffix of DEST; no suffix: CSV files)",
    )
    q.add_argument(
        "--fps",
        type=float,
        help="frames per second of the motions (dt = 1/fps); plans do not record it",
    )
    q.add_argument("--T", type=int, help="resample the source's demos to this horizon")
    q.add_argument("--state-key", help="HDF5 / LeRobot source: the state key")
    q.add_argument("--scene-key", action="append", help="LeRobot source: a scene feature")
    q.add_argument("--episodes", help="LeRobot source: episodes to read")
    q.add_argument("--task", default="torchikkt motion", help="LeRobot: the episodes' task text")
    q.add_argument("--robot-type", help="LeRobot: robot_type of meta/info.json")
    q.add_argument("--force", action="store_true", help="replace DEST if it exists")
    q.set_defaults(func=cmd_data_convert)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # --quiet is global and may stand anywhere (also among a Lightning run's flags)
    if "--quiet" in argv[: argv.index("--") if "--" in argv else len(argv)]:
        from .progress import set_quiet

        set_quiet(True)
        argv = [a for a in argv if a != "--quiet"]
    # `torchikkt fit --config X.yaml ...` with a LightningCLI config trains through Lightning
    # (kernel, neural and linear costs; checkpoints, --ckpt_path resume, DDP); `torchikkt
    # train` is the same run by its own name.
    from .train.cli import wants_lightning  # imports no Lightning

    if argv[:1] == ["train"] and wants_lightning(["fit", *argv[1:]]):
        argv = ["fit", *argv[1:]]
    if wants_lightning(argv):
        from .train.cli import main as lightning_main

        try:
            lightning_main(argv)
        except SystemExit as exc:
            if exc.code is None or isinstance(exc.code, int):
                return exc.code or 0
            print(exc.code, file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("torchikkt fit: interrupted", file=sys.stderr)
            return 130
        return 0
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra and args.command != "fit":
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.extra = extra
    try:
        args.func(args)
    except (IKKTError, OSError) as err:
        if os.environ.get("TORCHIKKT_TRACEBACK"):
            raise
        print(one_line_error(f"torchikkt {args.command}", err), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"torchikkt {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
