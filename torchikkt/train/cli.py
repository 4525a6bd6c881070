"""``torchikkt fit --config recipes/NAME.yaml`` for LightningCLI recipes.

A LightningCLI recipe has the top-level keys ``model`` (``class_path`` one of
:class:`~torchikkt.train.LinearCostModule`, :class:`~torchikkt.train.KernelCostModule`,
:class:`~torchikkt.train.NeuralCostModule`, and its ``init_args``), ``data`` (the
:class:`~torchikkt.train.DemoDataModule` arguments) and ``trainer`` (Lightning's
``Trainer`` arguments); optionally ``seed_everything``, ``optimizer``, ``lr_scheduler``
and ``ckpt_path``. The init signatures are the schema: unknown keys are errors. Any key can
be overridden on the command line (``--trainer.max_epochs 5``); ``--ckpt_path FILE`` resumes
a run; ``--output DIR`` makes ``DIR`` the run folder (instead of ``runs/NAME/version_k``).

Defaults (overridable): a CSV logger under ``runs/``, a ``checkpoint`` section
(Lightning's ``ModelCheckpoint``, ``save_last: true``), the progress bar, CPU, one device,
logging every step, the :class:`~torchikkt.train.EvaluationCallback` (report.json, plots
and the printed summary at the end of ``fit``), ``inference_mode: false`` (the validation
loss differentiates the cost with respect to ``x``), seed 0.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["SUBCOMMANDS", "is_lightning_config", "main", "output_overrides", "wants_lightning"]

SUBCOMMANDS = ("fit", "validate", "test", "predict")


def is_lightning_config(path: str | Path) -> bool:
    """Whether a YAML file is a LightningCLI recipe (a top-level ``model``, ``data`` or
    ``trainer`` key) rather than a torchikkt exact-fit recipe. Imports no Lightning."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    return isinstance(data, dict) and bool({"model", "data", "trainer"} & set(data))


def _config_path(argv: list[str]) -> str | None:
    for i, arg in enumerate(argv):
        if arg in ("--config", "-c") and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--config="):
            return arg.split("=", 1)[1]
    return None


def wants_lightning(argv: list[str]) -> bool:
    """Whether ``torchikkt ARGV`` is ``fit --config X.yaml`` with a LightningCLI recipe
    (then hand ``argv`` to :func:`main`). Imports no Lightning.

    Args:
        argv: the arguments after the program name, e.g. ``sys.argv[1:]``.
    """
    if not argv or argv[0] != "fit":
        return False
    path = _config_path(argv)
    return path is not None and is_lightning_config(path)


TRAINER_DEFAULTS = {
    "accelerator": "cpu",
    "devices": 1,
    "log_every_n_steps": 1,
    "enable_progress_bar": True,  # main(): only on a terminal and without --quiet
    "inference_mode": False,  # validation differentiates costs (KKT loss of autograd costs)
    "logger": {
        "class_path": "lightning.pytorch.loggers.CSVLogger",
        "init_args": {"save_dir": "runs"},
    },
}


def _cli_class(force: bool = False, contract: bool = False, held: bool = False):
    """The LightningCLI class; ``contract``: hold the logger's run folder (the default
    ``runs/NAME/version_k``, or a recipe's fixed version) under the output-folder contract
    (:func:`torchikkt.io.run_folder`, ``force`` as ``--force``) while the run writes;
    ``held`` (or ``contract``): the run folder is held so (by ``main`` for ``--output``),
    and the CSV logger is told so (:func:`_tell_logger_the_folder_is_held`)."""
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.cli import LightningCLI

    from ..errors import IKKTError

    class IKKTLightningCLI(LightningCLI):
        """LightningCLI with a configurable ``checkpoint`` section (``ModelCheckpoint``);
        torchikkt errors raised while the classes are built (a bad term dict, say) come out
        as themselves, not wrapped in jsonargparse's union message."""

        def add_arguments_to_parser(self, parser) -> None:
            parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
            parser.set_defaults({"checkpoint.save_last": True})

        def instantiate_classes(self) -> None:
            try:
                super().instantiate_classes()
            except Exception as err:
                cause = _ikkt_cause(err, IKKTError)
                if cause is None:
                    raise
                raise cause from None

        def _run_subcommand(self, subcommand: str) -> None:
            # A run that fails before it wrote anything of its own leaves no version_N folder.
            log_dir = _log_dir(self.trainer)
            existed = log_dir is not None and log_dir.exists()
            try:
                with contextlib.ExitStack() as stack:
                    if contract and subcommand == "fit" and log_dir is not None:
                        from ..io import run_folder

                        if not existed:  # the logger makes its folder: it sees it empty
                            with contextlib.suppress(Exception):
                                _ = getattr(self.trainer.logger, "experiment", None)

                        # one run per folder (a concurrent run that drew the same version
                        # exits 2 naming this one), a rerun into a fixed version refused
                        # without --force, the earlier run's files back if this one fails
                        stack.enter_context(
                            run_folder(log_dir, "fit", force=force, writes=LIGHTNING_FILES)
                        )
                    if (held or contract) and subcommand == "fit":
                        _tell_logger_the_folder_is_held(self.trainer.logger)
                    if subcommand == "fit":
                        check_exact_fit_trainer(self.model, self.trainer)
                    super()._run_subcommand(subcommand)
            except BaseException:
                if log_dir is not None and not existed:
                    _remove_if_empty_run(log_dir)
                raise

    return IKKTLightningCLI


def check_exact_fit_trainer(model, trainer) -> None:
    """Refuse Trainer options that act on gradients for a cost solved exactly.

    A module whose cost is solved, not trained (``automatic_optimization`` false: the
    linear cost with ``solve_exact``, the kernel cost) runs Lightning's manual optimization,
    where ``gradient_clip_val`` and ``accumulate_grad_batches`` have nothing to act on.

    Raises:
        ConfigError: either is set, naming it and the two fixes.
    """
    from ..errors import ConfigError

    if getattr(model, "automatic_optimization", True):
        return
    given = []
    if getattr(trainer, "gradient_clip_val", None) not in (None, 0, 0.0):
        given.append(f"trainer.gradient_clip_val={trainer.gradient_clip_val}")
    if getattr(trainer, "accumulate_grad_batches", 1) != 1:
        given.append(f"trainer.accumulate_grad_batches={trainer.accumulate_grad_batches}")
    if given:
        raise ConfigError(
            f"{type(model).__name__} solves its cost exactly (no gradient steps), so "
            f"{' and '.join(given)} would act on nothing: drop "
            f"{'them' if len(given) > 1 else 'it'}, or train the cost by gradient steps "
            f"(model.init_args.solve_exact: false, where the module has it)"
        )


def _tell_logger_the_folder_is_held(logger) -> None:
    """Give a :class:`~lightning.pytorch.loggers.CSVLogger` an experiment writer that knows
    its folder is held by the output contract.

    Lightning's writer warns "Experiment logs directory ... exists and is not empty" (and
    deletes a ``metrics.csv`` there) whenever the folder lists anything, so it warned on
    every ``--output`` run and every ``--force`` rerun: the contract's own hidden files (the
    lock, the journal, the earlier run's files set aside) are in it. Those are no earlier
    logs; the earlier run's ``metrics.csv`` was already set aside (and comes back if this
    run fails), so only files the contract did not set aside still count. Other loggers
    are left as they are.
    """
    from lightning.pytorch.loggers import CSVLogger
    from lightning.pytorch.loggers.csv_logs import ExperimentWriter

    from ..io import contract_file

    if not isinstance(logger, CSVLogger) or getattr(logger, "_experiment", None) is not None:
        return

    class HeldFolderWriter(ExperimentWriter):
        def _check_log_dir_exists(self) -> None:
            entries = os.listdir(self.log_dir) if os.path.isdir(self.log_dir) else []
            if any(not contract_file(name) for name in entries):
                super()._check_log_dir_exists()

    os.makedirs(logger.root_dir, exist_ok=True)
    logger._experiment = HeldFolderWriter(log_dir=logger.log_dir)


def _log_dir(trainer) -> Path | None:
    logger = getattr(trainer, "logger", None)
    try:
        d = getattr(logger, "log_dir", None) if logger is not None else None
    except Exception:  # a logger that cannot tell yet
        return None
    return Path(d) if d else None


# What Lightning / LightningCLI write into a run folder before any training happened.
_BOOKKEEPING = {"config.yaml", "hparams.yaml", "metrics.csv"}


def _remove_if_empty_run(log_dir: Path) -> None:
    """Remove ``log_dir`` when it holds only bookkeeping files (no checkpoint, no metrics)."""
    import shutil

    if not log_dir.is_dir():
        return
    for f in log_dir.rglob("*"):
        if f.is_file() and (f.name not in _BOOKKEEPING or f.name == "metrics.csv" and _has_rows(f)):
            return
    shutil.rmtree(log_dir, ignore_errors=True)


def _has_rows(path: Path) -> bool:
    try:
        return len(path.read_text().splitlines()) > 1
    except OSError:
        return True


def _ckpt_path(args: list[str]) -> str | None:
    for i, arg in enumerate(args):
        if arg == "--ckpt_path" and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith("--ckpt_path="):
            return arg.split("=", 1)[1]
    return None


def check_checkpoint(path: str) -> None:
    """Check that ``--ckpt_path`` names a readable Lightning checkpoint before training.

    A checkpoint (``torch.save``) is a zip archive; a truncated or text file fails here with
    one line instead of a traceback from deep inside ``torch.load`` after the set-up.
    ``"last"``, ``"best"`` and ``"hpc"`` are Lightning's own names and pass through.

    Raises:
        InputFileError: no such file (or a folder).
        SchemaError: not a zip archive, or a damaged one.
        UnsafeFileError: it pickles objects outside the allow-list (none of them run).
    """
    import zipfile

    from ..errors import InputFileError, SchemaError

    if path in ("last", "best", "hpc", "registry"):
        return
    p = Path(path)
    if not p.is_file():
        what = "is a folder" if p.is_dir() else "does not exist"
        raise InputFileError(
            f"--ckpt_path {path}: {what}; give a .ckpt file written by a Lightning run "
            f"(runs/NAME/version_N/checkpoints/last.ckpt)"
        )
    try:
        with zipfile.ZipFile(p) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise SchemaError(
            f"--ckpt_path {path}: not a Lightning checkpoint ({err}); it is truncated or of "
            f"another kind: give a .ckpt file written by a Lightning run"
        ) from None
    if bad is not None:
        raise SchemaError(f"--ckpt_path {path}: a damaged checkpoint (member {bad!r})")
    from ..io import load_torch_file

    # Lightning reads it with torch's default (weights_only=True from torch 2.6); checking
    # here names the file and the cause in one line, before any set-up
    load_torch_file(p)


def _ikkt_cause(err: BaseException | None, kind: type) -> BaseException | None:
    seen = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, kind):
            return err
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return None


LIGHTNING_FILES = ("metrics.csv", "report.json", "config.yaml", "hparams.yaml")
"""Files a Lightning run writes into its ``--output`` folder (besides ``checkpoints/``)."""


def _output_target(argv: list[str]) -> str | None:
    for i, arg in enumerate(argv):
        if arg == "--output" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--output="):
            return arg.split("=", 1)[1]
    return None


def output_overrides(argv: list[str]) -> list[str]:
    """``argv`` with ``--output DIR`` (or ``--output=DIR``) turned into the logger overrides
    that make ``DIR`` the run folder itself (``save_dir DIR``, empty ``name`` and
    ``version``): metrics, checkpoints, config, report and plots go to ``DIR`` as the files
    of an exact-fit recipe do. The overrides come last, after ``--config``.

    Args:
        argv: LightningCLI arguments, e.g. ``["fit", "--config", "X.yaml", "--output", "d"]``.
    """
    out: list[str] = []
    target = None
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--output" and i + 1 < len(argv):
            target = argv[i + 1]
            i += 2
            continue
        if arg.startswith("--output="):
            target = arg.split("=", 1)[1]
        else:
            out.append(arg)
        i += 1
    if target is None:
        return out
    base = "--trainer.logger.init_args."
    return [*out, f"{base}save_dir", target, f"{base}name", "", f"{base}version", ""]


# Lightning's one-line notices ("GPU available", "Seed set to", the litlogger / litmodels
# tips) are INFO records of these loggers; Lightning's documented switch for console
# output is the loggers' level (warnings and errors still show).
_NOTICE_LOGGERS = (
    "lightning.pytorch.utilities.rank_zero",
    "lightning.fabric.utilities.rank_zero",
    "lightning.fabric.utilities.seed",
)


@contextmanager
def _lightning_console(args: list[str]) -> Iterator[None]:
    """The block run with ``args`` as the command line (``sys.argv[1:]``) and Lightning's
    INFO notices off; both restored afterwards.

    LightningCLI reads its arguments from ``sys.argv`` unless given ``args=`` (meant for
    calls from Python, and it warns when the process has command-line arguments too), and
    Lightning's DDP launcher restarts the script with ``sys.argv``: so the arguments go
    where both read them, rewritten (``--output`` resolved into logger overrides), and the
    children start with the same run.
    """
    import logging

    argv = sys.argv
    levels = {name: logging.getLogger(name).level for name in _NOTICE_LOGGERS}
    sys.argv = [(argv[:1] or ["torchikkt"])[0], *args]
    for name in _NOTICE_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)
    try:
        yield
    finally:
        sys.argv = argv
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


def main(argv: list[str] | None = None) -> None:
    """Run LightningCLI with the torchikkt modules.

    Args:
        argv: the arguments after the program name, e.g.
            ``["fit", "--config", "recipes/neural_reach2d.yaml"]``; a missing subcommand
            means ``fit``. ``None``: ``sys.argv[1:]``.

    Raises:
        SystemExit: 2 for a bad config (jsonargparse's message, or one line for a torchikkt
            error such as a bad term dict or a missing demo file).
    """
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    from ..config import recipe_context
    from ..errors import IKKTError
    from ..progress import enabled
    from .data import DemoDataModule
    from .module import EvaluationCallback, KKTModule

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in SUBCOMMANDS and args[0] not in ("-h", "--help"):
        args = ["fit", *args]
    force = "--force" in args
    args = [a for a in args if a != "--force"]
    target = _output_target(args)
    args = output_overrides(args)
    try:
        ckpt = _ckpt_path(args)
        if ckpt is not None:
            check_checkpoint(ckpt)
        defaults = {
            **TRAINER_DEFAULTS,
            # Lightning's bar writes to stdout: drawn on a terminal, not into pipes and logs
            "enable_progress_bar": enabled(sys.stdout),
            # the evaluation at the end of training is a callback (report.json, plots)
            "callbacks": [EvaluationCallback()],
        }
        # DDP's launcher restarts this program per rank: rank 0 holds the folder
        main_rank = int(os.environ.get("LOCAL_RANK", "0") or 0) == 0
        with contextlib.ExitStack() as stack:
            if target is not None and args[0] == "fit" and main_rank:
                from ..io import run_folder

                # the output-folder contract: locked, a rerun refused without --force, the
                # earlier run's files (metrics.csv, checkpoints, report) set aside and back
                # in place if this one fails
                stack.enter_context(run_folder(target, "fit", force=force, writes=LIGHTNING_FILES))
            # the arguments where LightningCLI and its DDP launcher read them, no notices
            stack.enter_context(_lightning_console(args))
            # relative paths of the recipe: the current folder, else beside it (torchikkt.config)
            stack.enter_context(recipe_context(_config_path(args)))
            _cli_class(
                force=force,
                contract=target is None and main_rank,
                held=target is not None and main_rank,
            )(
                KKTModule,
                DemoDataModule,
                subclass_mode_model=True,
                trainer_defaults=defaults,
                seed_everything_default=0,
                save_config_kwargs={"overwrite": True},
                args=None,  # sys.argv[1:], set by _lightning_console
            )
    except (IKKTError, OSError, MisconfigurationException) as err:
        # Lightning's MisconfigurationException (--trainer.max_epochs -5, an accelerator
        # this machine lacks) is a bad input like any other: one line, exit 2
        if os.environ.get("TORCHIKKT_TRACEBACK"):
            raise
        from ..errors import one_line_error

        print(one_line_error(f"torchikkt {args[0]}", err), file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":  # pragma: no cover
    main()
