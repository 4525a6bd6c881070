"""The evaluation at the end of a Lightning fit: ``report.json``, plots, the printed summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch

__all__ = ["EvaluationCallback", "format_report"]


def _jsonable(v):
    if isinstance(v, torch.Tensor):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    return str(v)


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


def format_report(rep: dict[str, Any]) -> str:
    """The summary ``torchikkt fit`` prints for a Lightning run."""
    training = rep.get("training") or {}
    steps = training.get("global_step", 0)
    lines = [f"{rep['recipe']} ({rep['cost']}): {steps} training step{'' if steps == 1 else 's'}"]
    ex = rep.get("fit")
    if isinstance(ex, dict) and "table" in ex:
        lines.append(ex["table"])
    if isinstance(ex, dict) and "width_table" in ex:
        lines.append(ex["width_table"])
    if isinstance(ex, dict):
        keep = {k: v for k, v in ex.items() if k not in ("table", "width_table", "cv")}
        lines.append("exact fit: " + ", ".join(f"{k}={_short(v)}" for k, v in keep.items()))
    if rep.get("truth_rel_error") is not None:
        lines.append(f"relative error to the hidden weights {rep['truth_rel_error']:.3e}")
    loss = rep["kkt_loss"]
    if loss.get("initial_train") is not None:
        lines.append(f"initial train KKT loss {loss['initial_train']:.3e}")
    lines.append(f"train KKT loss (mean per demo) {loss['train']:.3e}")
    if loss.get("val") is not None:
        lines.append(f"held-out KKT loss (mean per demo) {loss['val']:.3e}")
    plans = rep.get("plans")
    if plans:
        lines.append(
            f"plans of the {plans['on']}: RMSE to the demos {_fmt(plans['rmse'])} "
            f"(status {', '.join(sorted(set(plans['status'])))})"
        )
        lines.append(f"  initial guess (mean demo) RMSE {_fmt(plans['initial_guess_rmse'])}")
        if plans.get("baseline_rmse") is not None:
            lines.append(f"  initial cost's plans RMSE {_fmt(plans['baseline_rmse'])}")
    if training.get("checkpoint"):
        lines.append(f"checkpoint: {training['checkpoint']}")
    if training.get("plot_error"):
        lines.append(f"plots failed: {training['plot_error']}")
    for k, v in rep.get("files", {}).items():
        lines.append(f"{k:>8}: {v}")
    return "\n".join(lines)


def _short(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return v


class EvaluationCallback(pl.Callback):
    """Evaluation at the end of training, as a Lightning callback: on rank 0 it writes the
    run's ``report.json`` (:mod:`torchikkt.report` layout: the module's :meth:`~KKTModule.report`
    plus the training facts), the module's PNG plots (when its ``plots`` is true) into the
    logger's directory, and prints the summary.

    ``torchikkt fit`` adds it to every Lightning run; a :class:`KKTModule` trained by a
    ``Trainer`` without it evaluates itself the same way in its ``on_fit_end``.

    Args:
        echo: print the summary (:func:`format_report`).
    """

    def __init__(self, echo: bool = True) -> None:
        super().__init__()
        self.echo = bool(echo)

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        from .module import KKTModule

        if not isinstance(pl_module, KKTModule) or pl_module.cost is None:
            return
        log_dir = trainer.log_dir  # a collective under DDP: every rank asks
        if not trainer.is_global_zero:
            return
        rep = pl_module.report()
        out = Path(log_dir or ".")
        out.mkdir(parents=True, exist_ok=True)
        plot_error = None
        if pl_module.plots:
            try:
                rep["files"] = pl_module.write_plots(out)
            except Exception as err:  # plotting must not lose a finished training
                plot_error = f"{type(err).__name__}: {err}"
        checkpoint = trainer.checkpoint_callback
        ckpt = getattr(checkpoint, "last_model_path", "") or getattr(
            checkpoint, "best_model_path", ""
        )
        rep["training"] = {
            "global_step": int(trainer.global_step),
            "checkpoint": ckpt or None,
            "plot_error": plot_error,
        }
        path = out / "report.json"
        rep["files"]["report"] = str(path)
        path.write_text(json.dumps(rep, indent=2, default=_jsonable) + "\n")
        pl_module.last_report = rep
        if self.echo:
            print(format_report(rep), flush=True)
