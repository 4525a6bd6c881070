"""The grammar of the ``torchikkt`` command line: every command, argument and help text.

:func:`build_parser` builds the :mod:`argparse` parser, one small function per command;
the commands' actions are the ``handlers`` it is given (:mod:`torchikkt.cli` passes its
``cmd_*`` functions), so this module imports nothing of the library. The CLI reference in
the docs is generated from (and checked against) this parser.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping

__all__ = ["HANDLER_NAMES", "build_parser"]

Handlers = Mapping[str, Callable]

HANDLER_NAMES = (
    "fit",
    "train",
    "plan",
    "make_demos",
    "bench",
    "reproduce",
    "recipes_list",
    "recipes_copy",
    "view",
    "data_inspect",
    "data_convert",
)
"""The names of the actions :func:`build_parser` needs (``data_inspect``: ``data inspect``)."""


def _force(parser: argparse.ArgumentParser, text: str) -> None:
    """The ``--force`` switch of a command that writes (what it replaces: ``text``)."""
    parser.add_argument("--force", action="store_true", help=text)


def _no_plots(parser: argparse.ArgumentParser, text: str) -> None:
    """The ``--no-plots`` switch of a command that draws PNG figures (which: ``text``)."""
    parser.add_argument(
        "--no-plots",
        dest="plots",
        action="store_false",
        default=None,
        help=f"draw no figures ({text}; the recipe key `plots: false` does the same): "
        "matplotlib's import and drawing take most of the time beyond the work itself",
    )


def _fit(sub, handlers: Handlers) -> None:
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
    _force(
        p,
        "replace the results of an earlier fit in the output folder (and files there "
        "that torchikkt did not make); without it such a rerun is refused",
    )
    _no_plots(p, "an exact-fit recipe's weights.png")
    p.set_defaults(func=handlers["fit"])


def _train(sub, handlers: Handlers) -> None:
    p = sub.add_parser(
        "train",
        help="train a Lightning recipe (the same as fit with a model/data/trainer recipe)",
        description="Train a LightningCLI recipe (top-level model/data/trainer): the same run "
        "as `torchikkt fit --config RECIPE`, with any Lightning flag (--trainer.max_epochs 5, "
        "--ckpt_path FILE). Exact-fit recipes are fitted by `torchikkt fit`.",
    )
    p.add_argument("--config", required=True, help="LightningCLI recipe YAML")
    p.add_argument("--output", help="the run folder (default runs/NAME/version_k)")
    p.set_defaults(func=handlers["train"])


def _plan(sub, handlers: Handlers) -> None:
    p = sub.add_parser("plan", help="plan the recipe's scenes with the fitted cost")
    p.add_argument("--config", required=True, help="exact-fit recipe YAML with a scenes section")
    p.add_argument("--cost", help="fitted cost.npz (default: OUTPUT/cost.npz)")
    p.add_argument(
        "--output",
        help="directory of plan.npz, plan.json, plan.png and of the default cost.npz "
        "(default: the recipe's output, runs/NAME)",
    )
    _force(
        p,
        "replace an earlier plan in the output folder (and plan files torchikkt did not "
        "make); without it such a rerun is refused",
    )
    _no_plots(p, "plan.png, and a robot recipe's ee_paths.png and joints.png")
    p.set_defaults(func=handlers["plan"])


def _make_demos(sub, handlers: Handlers) -> None:
    p = sub.add_parser("make-demos", help="plan demos with the recipe's hidden 'truth' weights")
    p.add_argument(
        "--config", required=True, help="recipe YAML with truth, demo_scenes, horizon, state_dim"
    )
    p.add_argument("--output", help="demo file (default: the recipe's demos path)")
    _force(p, "replace an existing demo file that make-demos did not make (or that was edited)")
    p.set_defaults(func=handlers["make_demos"])


def _bench(sub, handlers: Handlers) -> None:
    p = sub.add_parser("bench", help="benchmarks that print measured figures")
    p.add_argument(
        "what",
        help="the benchmark: fit (exact-fit time and memory), plan (planner vs CasADi + "
        "IPOPT), kinematics (FK and feature Jacobians of the shipped arm), fk (robot terms, "
        "analytic derivatives vs torch.func), or `list` to describe the registered ones",
    )
    p.add_argument("--json", help="write the rows to this JSON file")
    _force(p, "replace an existing --json file; without it the run is refused before it starts")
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
    p.add_argument(
        "--rows",
        default=None,
        metavar="PATTERN",
        help="plan: run only the rows of the suite whose label matches this regular "
        "expression (re.search); labels are 'PROBLEM T=.. B=..' as the tables print them "
        "('arm7 T=50 B=1', 'fk_panda_wide T=30 B=64'; the convex table: 'arm7 T=50'), e.g. "
        "--suite fk --rows 'iiwa7.*B=1$'",
    )
    p.set_defaults(func=handlers["bench"])


def _reproduce(sub, handlers: Handlers) -> None:
    p = sub.add_parser("reproduce", help="reproduce an experiment of the paper (or LASA)")
    p.add_argument(
        "name",
        help="the experiment: point2d, time-profile, noise, box-slide, door, drawer, lasa, "
        "pdp-arm, transfer, or `list` to describe the registered ones",
    )
    p.add_argument("--json", help="write the table rows to this JSON file")
    p.add_argument("--output", help="directory of figures (default runs/reproduce/NAME)")
    p.add_argument("--quick", action="store_true", help="a small fast version")
    _force(
        p,
        "replace the results of an earlier run of the experiment in the output folder (and "
        "files there it did not make) and an existing --json file; without it such a rerun "
        "is refused",
    )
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
        "--cost",
        choices=("position", "velocity"),
        help="lasa only: the learned cost, position tracking (default) or position and "
        "velocity tracking (issue 24's idea)",
    )
    p.add_argument(
        "--tasks",
        nargs="*",
        metavar="TASK",
        help="noise only: tasks to run, of time-profile, contact-reach, box-slide (default all)",
    )
    p.add_argument(
        "--task",
        choices=("plane", "via", "hinge", "all"),
        help="transfer only: the robot task, a plane contact (default), a via region, a door "
        "hinge, or all three",
    )
    p.set_defaults(func=handlers["reproduce"])


def _recipes(sub, handlers: Handlers) -> None:
    p = sub.add_parser("recipes", help="the recipes that ship with torchikkt")
    rsub = p.add_subparsers(dest="recipes_command", required=True)
    q = rsub.add_parser("list", help="list the shipped recipes (name, kind, what it shows)")
    q.set_defaults(func=handlers["recipes_list"])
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
    _force(q, "overwrite files that exist")
    q.set_defaults(func=handlers["recipes_copy"])


def _view(sub, handlers: Handlers) -> None:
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
    _force(p, "replace an existing page; without it the run is refused before it draws")
    p.set_defaults(func=handlers["view"])


def _data(sub, handlers: Handlers) -> None:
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
    q.set_defaults(func=handlers["data_inspect"])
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
    _force(q, "replace DEST if it exists")
    q.set_defaults(func=handlers["data_convert"])


COMMANDS = (_fit, _train, _plan, _make_demos, _bench, _reproduce, _recipes, _view, _data)
"""The commands in the order of ``torchikkt -h``."""


def build_parser(handlers: Handlers, version: str) -> argparse.ArgumentParser:
    """The parser of ``torchikkt``; each (sub)command calls ``handlers[NAME]`` (args).

    Args:
        handlers: :data:`HANDLER_NAMES` -> the function that runs it.
        version: what ``--version`` prints after ``torchikkt``.
    """
    parser = argparse.ArgumentParser(
        prog="torchikkt",
        description="Inverse KKT: learn trajectory costs from demonstrations, plan with them.",
    )
    parser.add_argument("--version", action="version", version=f"torchikkt {version}")
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (they show only on a terminal anyway); anywhere on the line, "
        "and TORCHIKKT_QUIET=1 does the same",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub, handlers)
    return parser
