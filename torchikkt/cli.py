"""The ``torchikkt`` command line: fit, plan, make-demos, view, bench.

Only this module prints and exits. Library errors (:class:`IKKTError`) and OS errors on the
user's paths become one line on stderr, ``torchikkt CMD: error: ...``, and exit status 2
(argparse's own usage errors are 2 too); Ctrl-C is 130. Set ``TORCHIKKT_TRACEBACK=1`` to
see the traceback instead. Other exceptions are bugs and keep their traceback (status 1).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

from .errors import ConfigError, IKKTError, one_line_error


def _json_file(stack: contextlib.ExitStack, args) -> str | None:
    """Hold the ``--json`` destination for the run (:func:`torchikkt.io.output_file`):
    checked before the work (a bench or reproduction can be long), locked, an existing file
    refused without ``--force``, the earlier file back if the run fails."""
    if not args.json:
        return None
    from .io import output_file

    return str(stack.enter_context(output_file(args.json, force=args.force)))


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
    output = Path(args.output) if args.output else None
    run = run_fit(recipe, output, force=args.force, plots=args.plots)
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
        plots=args.plots,
    )
    from .tables import print_rows

    print_rows(
        report["scenes"],
        ["scene", "status", "iterations", "objective", "violation", "stationarity"],
    )
    for scene in report["scenes"]:
        if scene.get("message"):
            print(f"scene {scene['scene']}: {scene['message']}")
    for k, v in report["files"].items():
        print(f"{k:>12}: {v}")


def _options(args, registry: dict, what: str, name: str) -> dict:
    """The registered entry's command-line options that were given (others are refused)."""
    options = {}
    keys = (
        "shapes",
        "seeds",
        "cost",
        "tasks",
        "task",
        "compile",
        "suite",
        "device",
        "batch",
        "rows",
    )
    for key in keys:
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


def _registered(args, name: str, entries, get, what: str):
    """The entry ``name`` of a registry and its given options; ``list`` prints the registry
    instead (then ``None``)."""
    if name == "list":
        for key, entry in entries().items():
            print(f"{key:<14} {entry.summary}")
        return None
    entry = get(name)
    return entry, _options(args, entries(), what, name)


def cmd_bench(args) -> None:
    # each bench module registers its benchmark (torchikkt.bench.registry)
    from .bench.registry import benchmarks, get_benchmark

    found = _registered(args, args.what, benchmarks, get_benchmark, "benchmark")
    if found is None:
        return
    bench, options = found
    with contextlib.ExitStack() as stack:
        path = _json_file(stack, args)
        rows = bench.run(**options)
        if path is not None:
            from .io import atomic_write_text

            atomic_write_text(path, json.dumps(rows, indent=2) + "\n")
            print(f"wrote {path}")


def cmd_reproduce(args) -> None:
    # each experiment module registers its experiment (torchikkt.experiments.registry)
    from .experiments.registry import experiments, get_experiment

    found = _registered(args, args.name, experiments, get_experiment, "experiment")
    if found is None:
        return
    from .io import recover_output_file, run_folder
    from .progress import planning

    exp, options = found
    if args.json:  # a killed run's --json back in place, whichever check refuses first
        recover_output_file(args.json)
    out = args.output or f"runs/reproduce/{args.name}"
    with contextlib.ExitStack() as stack:
        # the output-folder contract: the experiment's files are known when it ends, so
        # any file in the folder but an earlier run's of this experiment counts
        kind = f"reproduce {args.name}"
        stack.enter_context(run_folder(out, kind, force=args.force, exclusive=True))
        path = _json_file(stack, args)
        # a bar on a terminal: the plan in progress (scenes done, violation, stationarity)
        with planning(f"reproduce {args.name}"):
            exp.run(json_path=path, out_dir=out, quick=args.quick, **options)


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
    from .data import is_plan_file, load_demos, read_plan

    dest = Path(args.dest)
    dt = None if args.fps is None else 1.0 / args.fps
    fmt = args.to or _DEST_FORMATS.get(dest.suffix.lower(), "csv")
    # the output contract, held before the source is read: one run at a time, an existing
    # destination refused without --force, the earlier one back and no temporaries left
    # when the run fails
    with _converted_output(dest, fmt, args.force) as target:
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
        if fmt == "lerobot" and demos.dt is None:
            raise ConfigError(
                f"{args.source} records no time step (plans never do): pass --fps, the frames "
                "per second of the motions (1 / the recipe's dt)"
            )
        _write_converted(demos, dest, target, fmt, args)
    print(f"wrote {demos.D} demos (T = {demos.T}, n = {demos.n}, p = {demos.p}) to {dest}")


_DEST_FORMATS = {".npz": "npz", ".h5": "hdf5", ".hdf5": "hdf5", ".he5": "hdf5"}
"""``data convert``'s format from DEST's suffix (no known suffix: a folder of CSV files)."""


@contextlib.contextmanager
def _converted_output(dest: Path, fmt: str, force: bool):
    """Hold ``data convert``'s destination by the output contract: a file (npz, HDF5) by
    :func:`torchikkt.io.output_file`, a folder (CSV files, a LeRobot dataset) by
    :func:`torchikkt.io.run_folder`: every file in it counts as one the run replaces, and
    ``force`` replaces the folder as a whole, only where it holds a dataset of that format
    (never another folder)."""
    from .io import output_file, run_folder

    if fmt in ("npz", "hdf5"):
        with output_file(dest, force=force, flag="DEST") as path:
            yield path
        return
    if force:
        _check_replaceable(dest, fmt)
    kind = f"data convert --to {fmt}"
    with run_folder(dest, kind, force=force, exclusive=True, replace=True, flag="DEST") as d:
        yield d


def _check_replaceable(dest: Path, fmt: str) -> None:
    """Refuse a ``--force`` into a folder that holds something other than a dataset of
    ``fmt`` (a LeRobot dataset; CSV files only), which it would replace as a whole."""
    from .data.lerobot_format import is_lerobot_folder
    from .errors import OutputPathError

    visible = [p for p in dest.iterdir() if not p.name.startswith(".")] if dest.is_dir() else []
    if not visible:
        return
    ok = (
        is_lerobot_folder(dest)
        if fmt == "lerobot"
        else all(p.is_file() and p.suffix.lower() == ".csv" for p in visible)
    )
    if not ok:
        what = "no LeRobot dataset (no meta/info.json)" if fmt == "lerobot" else "other files"
        raise OutputPathError(
            f"{dest} holds {what}: --force replaces a {fmt} dataset folder as a whole, "
            f"never another folder; give a new or empty folder"
        )


def _write_converted(demos, dest: Path, target: Path, fmt: str, args) -> None:
    """Write ``demos`` into the held ``target`` (``dest``) in ``fmt``."""
    import os
    import shutil

    from .data import save_demos

    if fmt != "lerobot":
        save_demos(demos, target, format=fmt)
        return
    # the writer builds a dataset folder and moves it into place; the held folder stays
    # (its lock and the earlier dataset set aside), so build it inside and move it up
    staging = target / f".torchikkt-new.{os.getpid()}"
    try:
        save_demos(demos, staging, format="lerobot", task=args.task, robot_type=args.robot_type)
        for entry in sorted(staging.iterdir()):
            os.replace(entry, target / entry.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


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
    from .io import output_file

    out = Path(args.output) if args.output else source.default_output
    # the output contract of one file: an existing page is refused without --force, one
    # run at a time, and a failed or interrupted run leaves the earlier page in place
    with output_file(out, force=args.force, flag="--output") as page:
        written = write_view(source.view, page)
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
    """The parser of every command (:mod:`torchikkt.cli_parser`), calling the ``cmd_*``
    functions of this module."""
    from .cli_parser import HANDLER_NAMES
    from .cli_parser import build_parser as grammar

    handlers = {name: globals()[f"cmd_{name}"] for name in HANDLER_NAMES}
    return grammar(handlers, _version())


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
