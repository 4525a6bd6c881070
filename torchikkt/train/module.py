"""LightningModules that learn a cost with the inverse KKT loss.

:class:`KKTModule` holds the problem (constraints from term dicts), a cost built in
:meth:`~KKTModule.setup` from the training demos of :class:`~torchikkt.train.DemoDataModule`
(sizes ``T, n, p``; kernel centers; input standardization), and a :class:`~torchikkt.kkt.KKTLoss`.
Each training step logs ``train/kkt_loss``, the mean over the batch's demos of
``‖∇ₓL⁽ᵈ⁾‖²`` (a mean, so that DDP's gradient averaging over equal shards gives the
gradient of the full-batch loss); ``val/kkt_loss`` likewise on the held-out demos.

Three cost kinds:

* :class:`LinearCostModule` — :class:`~torchikkt.costs.SquaredFeatureCost` with weight
  maps; ``solve_exact: true`` runs the exact PIQP fit (:func:`~torchikkt.kkt.fit_linear`)
  in ``on_fit_start`` and the steps only log; otherwise Adam on the scale-free loss
  ``ℓ(w) / (Σw)²``.
* :class:`KernelCostModule` — :class:`~torchikkt.costs.kernel.KernelCost` centered on the
  training demos; width by leave-one-demo-out cross-validation
  (:func:`~torchikkt.kkt.cross_validate_width`) and ``α`` by the exact QP
  (:func:`~torchikkt.kkt.fit_kernel`) in ``on_fit_start``.
* :class:`NeuralCostModule` — :class:`~torchikkt.costs.neural.NeuralCost` trained by Adam
  on the KKT loss.

At the end of ``fit`` (rank 0) the module plans the scenes of the held-out demos (the
training demos when none are held out) from their start states, compares the plans with the
demos, writes ``report.json`` and PNG plots into the logger's directory and prints a
summary.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, TypeVar, cast

import lightning.pytorch as pl
import torch

from ..config import (
    FitSection,
    ProblemSection,
    build_weighted_cost,
    load_problem_section,
    problem_from_section,
    problem_section,
    resolve_input,
    robot_context,
    truth_rel_error,
    truth_weights,
)
from ..costs.base import Cost
from ..costs.kernel import KernelCost
from ..costs.neural import NeuralCost
from ..costs.squared import SquaredFeatureCost
from ..demos import DemoSet
from ..errors import ConfigError
from ..fit_options import FitOptions
from ..kkt import KKTLoss, cross_validate_width, fit_kernel, fit_linear
from ..problem import Problem, build_term
from ..report import new_report

_C = TypeVar("_C", bound=Cost)

__all__ = [
    "EvaluationCallback",
    "KKTModule",
    "KernelCostModule",
    "LinearCostModule",
    "NeuralCostModule",
    "ProblemSpec",
    "demo_mean_guess",
]


ProblemSpec = ProblemSection
"""The model's ``problem`` argument: :class:`torchikkt.config.ProblemSection`, the same
section (features, equalities, inequalities as term dicts, optional horizon) as a torchikkt
recipe's ``problem``."""


def demo_mean_guess(demos: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
    """Initial trajectories for the planner: the mean demo moved to start at ``x0``.

    The offset ``x0 - x̄_0`` fades out linearly over the horizon.

    Args:
        demos: ``(D, T+1, n)``.
        x0: ``(B, n)``.

    Returns:
        ``(B, T+1, n)`` with ``[:, 0] = x0``.
    """
    mean = demos.mean(0)
    t1 = demos.shape[1]
    fade = torch.linspace(1.0, 0.0, t1, dtype=demos.dtype, device=demos.device)[None, :, None]
    out = mean[None] + fade * (x0 - mean[0])[:, None, :]
    out[:, 0] = x0
    return out


class KKTModule(pl.LightningModule):
    """Base class: problem + cost + KKT loss. Subclasses implement :meth:`build_cost`.

    Args:
        problem: features and constraints as term dicts.
        problem_file: instead of ``problem``, a YAML file with a ``problem`` section (a
            torchikkt recipe, say).
        tol: activity tolerance of inequalities.
        nonneg: bound the multipliers of active inequalities below by 0.
        lr: Adam learning rate (gradient-trained costs).
        weight_decay: AdamW weight decay (0: plain Adam).
        evaluate_plans: plan the held-out scenes at the end of ``fit``.
        plan_options: options of :func:`torchikkt.plan.plan` for that.
        plots: write PNG plots at the end of ``fit``.
        robot: a robot and the objects of the state: the ``robot:`` section of a torchikkt
            recipe (:mod:`torchikkt.robot.recipe`; read by
            :func:`torchikkt.config.robot_context`), so the problem may use the robot term
            types (``position``, ``joint_limits``, ...). A relative ``urdf`` and
            ``problem_file`` follow the path rule (the current folder, else beside the
            recipe).
    """

    trainable = True
    #: The last report written by :class:`EvaluationCallback` (``None`` before).
    last_report: dict[str, Any] | None = None
    #: Whether the exact fit ran (a buffer, so that checkpoints remember it).
    fitted: torch.Tensor

    def __init__(
        self,
        problem: ProblemSpec | None = None,
        problem_file: str | None = None,
        tol: float = 1e-6,
        nonneg: bool = False,
        lr: float = 1e-2,
        weight_decay: float = 0.0,
        evaluate_plans: bool = True,
        plan_options: dict[str, Any] | None = None,
        plots: bool = True,
        robot: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if (problem is None) == (problem_file is None):
            raise ConfigError("give exactly one of model.problem and model.problem_file")
        if problem_file is not None:
            problem_file = str(resolve_input(problem_file, what="model.problem_file"))
        # the recipe's robot section, read as the exact-fit front end reads it
        self.context = robot_context(robot, None, "model.robot")
        spec = load_problem_section(problem_file) if problem_file is not None else problem
        if spec is None:  # not reached: exactly one of the two was checked above
            raise ConfigError("give exactly one of model.problem and model.problem_file")
        raw = dataclasses.asdict(spec) if isinstance(spec, ProblemSection) else spec
        self.spec: ProblemSection = problem_section(raw, "model.problem")  # recipes' schema
        for key, value, ok, expected in (
            ("tol", tol, tol > 0, "> 0"),
            ("lr", lr, lr > 0, "> 0 (the Adam step size)"),
            ("weight_decay", weight_decay, weight_decay >= 0, ">= 0"),
        ):
            if not ok or not math.isfinite(value):
                raise ConfigError(
                    f"model.init_args.{key}: expected a number {expected}, got {value}"
                )
        self.tol, self.nonneg = float(tol), bool(nonneg)
        self.lr, self.weight_decay = float(lr), float(weight_decay)
        self.evaluate_plans = bool(evaluate_plans)
        self.plan_options = {"warn": False, "tol_stationarity": 1e-6, **(plan_options or {})}
        self.plots = bool(plots)
        # check the term dicts now (cheap; the sizes come with the data)
        self._terms = self._build_terms()
        self.cost: Cost | None = None
        self.problem: Problem | None = None
        self.train_demos: DemoSet | None = None
        self.val_demos: DemoSet | None = None
        self._loss_cache: dict[tuple, KKTLoss] = {}
        self.info: dict[str, Any] = {}
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    # --- problem and cost ----------------------------------------------------------------

    def _build_terms(self):
        ctx = self.context

        def build(kind):
            out = []
            for i, s in enumerate(getattr(self.spec, kind)):
                at = f"model.problem.{kind}[{i}]"
                out.append(build_term(ctx.expand(s, at) if ctx else dict(s), at, ctx))
            return out

        return build("features"), build("equalities"), build("inequalities")

    def build_problem(self, demos: DemoSet) -> Problem:
        """The :class:`Problem` for the demos' sizes (fresh term objects), built from the
        problem section as the exact-fit recipes build theirs
        (:func:`torchikkt.config.problem_from_section`); it may have no features."""
        return problem_from_section(
            self.spec, demos.T, demos.n, demos.p, "model.problem", self.context
        )

    def build_cost(self, problem: Problem, demos: DemoSet) -> Cost:  # pragma: no cover
        """The cost for the training demos (subclasses)."""
        raise NotImplementedError

    def _not_set_up(self) -> ConfigError:
        return ConfigError(
            f"{type(self).__name__} is not set up: call setup_from(train_demos) first (a "
            f"Lightning Trainer does it in setup())"
        )

    def _need_problem(self) -> Problem:
        """The problem :meth:`setup_from` built (raises :class:`ConfigError` before)."""
        if self.problem is None:
            raise self._not_set_up()
        return self.problem

    def _prepared(self) -> tuple[Problem, DemoSet, Cost]:
        """The problem, training demos and cost that :meth:`setup_from` built.

        Raises:
            ConfigError: :meth:`setup_from` has not run yet.
        """
        if self.problem is None or self.train_demos is None or self.cost is None:
            raise self._not_set_up()
        return self.problem, self.train_demos, self.cost

    def _cost_as(self, kind: type[_C]) -> _C:
        """The cost, checked to be a ``kind`` (the class this module builds).

        Raises:
            ConfigError: not set up yet, or the cost was replaced by another kind.
        """
        cost = self.cost
        if cost is None:
            raise self._not_set_up()
        if not isinstance(cost, kind):
            raise ConfigError(
                f"{type(self).__name__} works on a {kind.__name__}, but its cost is a "
                f"{type(cost).__name__}; leave module.cost as build_cost() made it"
            )
        return cost

    def setup_from(self, train: DemoSet, val: DemoSet | None = None) -> None:
        """Build problem and cost from the training demos (``setup`` calls it)."""
        if self.cost is not None:
            return
        train = train.to(torch.float64)
        self.train_demos = train
        self.val_demos = val.to(torch.float64) if val is not None else None
        self.problem = self.build_problem(train)
        self.problem.check_demos(
            train.x, train.y, feasibility_tol=max(self.tol, 1e-6), names=train.names
        )
        self.cost = self.build_cost(self.problem, train)
        self._initial_cost_state = {k: v.clone() for k, v in self.cost.state_dict().items()}

    @classmethod
    def load_trained(cls, checkpoint: str | Path, demos: str | None = None) -> KKTModule:
        """A module with its learned cost from a checkpoint, ready to plan (no Trainer).

        The cost is rebuilt from the run's training demos (the data module's saved
        arguments, or the file ``demos``) and the checkpoint's state is loaded.

        Args:
            checkpoint: a ``.ckpt`` written by ``torchikkt fit``.
            demos: the demo file, when it has moved since training.

        Returns:
            The module (``module.cost``, ``module.problem``); call :meth:`plan_scenes` or
            :func:`torchikkt.plan.plan` with them.

        Raises:
            UnsafeFileError: the checkpoint pickles objects outside the allow-list (it is
                read with ``weights_only=True``: :func:`torchikkt.io.load_torch_file`).
            SchemaError: not a checkpoint.
        """
        from ..io import load_torch_file
        from .data import DemoDataModule

        ckpt = load_torch_file(checkpoint)  # weights_only: a foreign pickle never runs
        hparams = dict(ckpt.get("hyper_parameters", {}))
        for key in ("_instantiator", "_class_path"):
            hparams.pop(key, None)
        module = cls(**hparams)
        dm_args = dict(ckpt.get("datamodule_hyper_parameters", {}))
        for key in ("_instantiator", "_class_path"):
            dm_args.pop(key, None)
        if demos is not None:
            dm_args["demos"] = demos
        if "demos" not in dm_args:
            raise ConfigError(f"{checkpoint}: no demo file recorded; pass demos=PATH")
        dm = DemoDataModule(**dm_args)
        dm.setup("fit")
        module.setup_from(dm.train_data(), dm.val_set)
        module.load_state_dict(ckpt["state_dict"])
        return module

    def setup(self, stage: str) -> None:
        # Trainer.datamodule is set by lightning's data connector; its class does not declare it
        dm = self.trainer.datamodule if self.trainer is not None else None  # type: ignore[attr-defined]
        if dm is None or not hasattr(dm, "train_set"):
            raise ConfigError(
                "the KKT modules need torchikkt.train.DemoDataModule as their data module"
            )
        dm.setup(stage)
        self.setup_from(dm.train_data(), dm.val_set)

    # --- the loss ------------------------------------------------------------------------

    def loss_fn(self, split: str, x: torch.Tensor, y: torch.Tensor, index) -> KKTLoss:
        """A :class:`KKTLoss` with the active sets of this batch precomputed (cached)."""
        key = (split, tuple(int(i) for i in index))
        fn = self._loss_cache.get(key)
        if fn is None:
            if len(self._loss_cache) > 256:
                self._loss_cache.clear()
            fn = KKTLoss(
                self._need_problem(),
                x.detach(),
                y.detach(),
                tol=self.tol,
                nonneg=self.nonneg,
                reduction="mean",
            )
            self._loss_cache[key] = fn
        return fn

    def scale(self) -> torch.Tensor | float:
        """Divides the loss (1; the linear cost: ``(Σw)²``, making it scale free)."""
        return 1.0

    def kkt_loss(self, batch: dict, split: str) -> torch.Tensor:
        x = batch["x"].to(torch.float64)
        y = batch["y"].to(torch.float64)
        out = self.loss_fn(split, x, y, batch["index"])(self.cost)
        return out.loss / self.scale()

    def training_step(self, batch: dict, batch_idx: int):
        loss = self.kkt_loss(batch, "train")
        self.log(
            "train/kkt_loss",
            loss,
            on_step=True,
            on_epoch=True,
            prog_bar=True,
            sync_dist=True,
            batch_size=batch["x"].shape[0],
        )
        return loss if self.trainable else None

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        with torch.enable_grad():
            loss = self.kkt_loss(batch, "val").detach()
        self.log(
            "val/kkt_loss",
            loss,
            on_epoch=True,
            prog_bar=True,
            sync_dist=True,
            batch_size=batch["x"].shape[0],
        )

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        if self.weight_decay > 0:
            return torch.optim.AdamW(params, lr=self.lr, weight_decay=self.weight_decay)
        return torch.optim.Adam(params, lr=self.lr)

    # --- exact solves --------------------------------------------------------------------

    def exact_fit(self) -> dict[str, Any] | None:
        """Exact solve before training (subclasses); returns facts for the report."""
        return None

    def on_fit_start(self) -> None:
        if bool(self.fitted):
            self.info["exact"] = "restored from the checkpoint"
            return
        start = time.perf_counter()
        facts = self.exact_fit()
        if facts is not None:
            facts["seconds"] = time.perf_counter() - start
            self.info["exact"] = facts
            self.fitted.fill_(True)

    # --- evaluation at the end -----------------------------------------------------------

    def full_kkt(self, demos: DemoSet, cost: Cost | None = None) -> torch.Tensor:
        """Per-demo ``‖∇ₓL‖²`` (scale-free for the linear cost) of ``demos``, ``(D,)``."""
        cost = self.cost if cost is None else cost
        fn = KKTLoss(self._need_problem(), demos.x, demos.y, tol=self.tol, nonneg=self.nonneg)
        with torch.enable_grad():
            res = fn(cost).residuals.detach()
        if cost is not self.cost:
            return res
        with torch.no_grad():
            return res / self.scale()

    def initial_guess(self, x0: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Planner start for new scenes (the mean training demo moved to ``x0``)."""
        return demo_mean_guess(self._prepared()[1].x, x0)

    def plan_scenes(self, demos: DemoSet, cost: Cost | None = None):
        """Plan ``demos``' scenes from their starts; returns the :class:`PlanResult`."""
        from ..plan import plan

        problem, _, own = self._prepared()
        cost = own if cost is None else cost
        init = self.initial_guess(demos.x[:, 0], demos.y)
        # plan_options has warn: False unless the recipe asks for the warnings
        with torch.no_grad():
            return plan(cost, problem, init, demos.y, self.plan_options)

    def baseline_cost(self) -> Cost | None:
        """The cost to compare plans with (the initial cost), or ``None``."""
        return None

    def report(self) -> dict[str, Any]:
        """The run's ``report.json`` (:mod:`torchikkt.report` layout): losses, plan errors
        and facts of the fit (rank 0, end of ``fit``)."""
        _, demos, cost = self._prepared()
        logger = getattr(self.trainer, "logger", None) if self._trainer is not None else None
        exact = self.info.get("exact")
        rep = new_report(
            "lightning",
            # the logger's run name; with --output (empty name) the run folder's
            str(
                getattr(logger, "name", "")
                or Path(getattr(logger, "log_dir", "") or type(self).__name__).name
            ),
            type(cost).__name__,
            {"D": demos.D, "T": demos.T, "n": demos.n, "p": demos.p},
            params=sum(p.numel() for p in cost.parameters() if p.requires_grad),
            fit=exact if isinstance(exact, dict) else ({"note": exact} if exact else None),
        )
        rep["kkt_loss"]["train"] = float(self.full_kkt(demos).mean())
        if self.val_demos is not None:
            rep["kkt_loss"]["val"] = float(self.full_kkt(self.val_demos).mean())
        rep["kkt_loss"]["initial_train"] = self.info.get("initial_train_kkt_loss")
        if self.evaluate_plans:
            target = self.val_demos if self.val_demos is not None else demos
            res = self.plan_scenes(target)
            self._plans = (res.x.detach(), target)
            self._plan_multipliers = {k: v.detach() for k, v in res.multipliers.items()}
            guess = self.initial_guess(target.x[:, 0], target.y)
            base = self.baseline_cost()
            rb = self.plan_scenes(target, base) if base is not None else None
            rep["plans"] = {
                "on": "held-out demos" if self.val_demos is not None else "training demos",
                "rmse": _rmse(res.x, target.x),
                "status": list(res.status),
                "initial_guess_rmse": _rmse(guess, target.x),
                "baseline_rmse": None if rb is None else _rmse(rb.x, target.x),
            }
        return rep

    def write_plots(self, out: Path) -> dict[str, str]:
        """PNG files of the learned cost (subclasses add theirs)."""
        from .plots import plot_cost_landscape, plot_plans

        files = {}
        _, demos, cost = self._prepared()
        if demos.n >= 2:
            files["cost"] = str(
                plot_cost_landscape(cost, demos, out / "cost.png", title=type(self).__name__)
            )
        if getattr(self, "_plans", None) is not None:
            x, target = self._plans
            files["plans"] = str(plot_plans(x, target.x, demos.x, out / "plans.png"))
            if demos.n == 2:  # the 2-D page of torchikkt.viz: demos ghosted, plans, multipliers
                files["viewer"] = str(self._write_viewer(out / "viewer.html", x, target))
        return files

    def _write_viewer(self, path: Path, x: torch.Tensor, target: DemoSet) -> Path:
        from ..viz import Track, build_view, write_plot2d

        problem, demos, _ = self._prepared()
        lam = getattr(self, "_plan_multipliers", {})
        names = demos.names or [str(i) for i in range(demos.D)]
        tracks = [Track(n, "demo", xd, yd) for n, xd, yd in zip(names, demos.x, demos.y)]
        plan_names = target.names or [str(i) for i in range(target.D)]
        tracks += [
            Track(n, "plan", x[b], target.y[b], {k: v[b] for k, v in lam.items()})
            for b, n in enumerate(plan_names)
        ]
        view = build_view(
            tracks,
            problem=problem,
            title=type(self).__name__,
            dt=demos.dt,
            state_names=demos.x_names,
        )
        return write_plot2d(view, path)

    def on_fit_end(self) -> None:
        callbacks = getattr(self.trainer, "callbacks", None) or []
        if self.trainer is None or any(isinstance(cb, EvaluationCallback) for cb in callbacks):
            return
        # a Trainer built without the callback (Python use): evaluate all the same
        EvaluationCallback().on_fit_end(self.trainer, self)


def _jsonable(v):
    if isinstance(v, torch.Tensor):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    return str(v)


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


def _rmse(x: torch.Tensor, ref: torch.Tensor) -> list[float]:
    """Per-trajectory RMSE over steps of the state distance, ``(B,)`` as a list."""
    return (x - ref).pow(2).sum(-1).mean(1).sqrt().tolist()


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


# ------------------------------------------------------------------------------------------
# the three cost kinds
# ------------------------------------------------------------------------------------------


class LinearCostModule(KKTModule):
    """Squared features with weight maps; exact QP (``solve_exact``) or Adam.

    ``problem``, ``problem_file``, ``tol``, ``nonneg``, ``lr``, ``weight_decay``,
    ``evaluate_plans``, ``plan_options``, ``plots`` and ``robot`` are :class:`KKTModule`'s;
    ``method``, ``sparsity``, ``gamma``, ``p`` and ``relevance`` are options of
    :func:`fit_linear`.

    Args:
        weights: a weight map name / dict for every feature, or a mapping feature name ->
            map with an optional ``default`` (the recipe ``weights`` section).
        solve_exact: run :func:`~torchikkt.kkt.fit_linear` in ``on_fit_start``; the
            training steps then only log the loss.
        truth: hidden weights per feature (one value or one per active step) to report the
            relative error of the learned weights (``Σw = 1`` both).
    """

    def __init__(
        self,
        problem: ProblemSpec | None = None,
        problem_file: str | None = None,
        weights: str | dict[str, Any] = "direct",
        solve_exact: bool = True,
        method: str = "joint",
        sparsity: str | None = None,
        gamma: float = 0.0,
        p: float = 3.0,
        relevance: float = 1e-6,
        truth: dict[str, float | list[float]] | None = None,
        tol: float = 1e-6,
        nonneg: bool = False,
        lr: float = 1e-2,
        weight_decay: float = 0.0,
        evaluate_plans: bool = True,
        plan_options: dict[str, Any] | None = None,
        plots: bool = True,
        robot: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            problem,
            problem_file,
            tol,
            nonneg,
            lr,
            weight_decay,
            evaluate_plans,
            plan_options,
            plots,
            robot=robot,
        )
        self.weights_spec = weights
        self.solve_exact = bool(solve_exact)
        self.trainable = not self.solve_exact
        # the recipe's fit section, read as the exact-fit front end reads it (its checks and
        # messages), kept as the fit's options
        self.fit_section = FitSection(
            tol=tol, nonneg=nonneg, method=method, sparsity=sparsity, gamma=gamma, p=p,
            relevance=relevance,
        )  # fmt: skip
        self.fit_options: FitOptions = self.fit_section.to_options()
        self.truth = truth
        if not self._terms[0]:
            raise ConfigError("LinearCostModule needs model.problem.features")

    def build_cost(self, problem: Problem, demos: DemoSet) -> SquaredFeatureCost:
        cost = build_weighted_cost(self.weights_spec, problem)
        truth_weights(self.truth, problem, "model.truth")  # checked before any training
        return cost

    def scale(self):
        return self._cost_as(SquaredFeatureCost).slot_weights().sum().pow(2)

    def exact_fit(self):
        if not self.solve_exact:
            return None
        d = self.train_demos
        res = fit_linear(self.cost, self.problem, d.x, d.y, options=self.fit_options)
        self.fit_result = res
        facts = {"status": res.status, "qp_loss": res.loss, "table": res.table()}
        err = self.truth_error()
        if err is not None:
            facts["truth_rel_error"] = err
        return facts

    def truth_error(self) -> float | None:
        """Relative error of the learned slot weights to ``truth`` (both ``Σw = 1``), as
        :func:`torchikkt.config.truth_rel_error` computes it for exact-fit recipes."""
        cost, problem = self._cost_as(SquaredFeatureCost), self._need_problem()
        with torch.no_grad():
            return truth_rel_error(cost.slot_weights(), self.truth, problem, "model.truth")

    def report(self):
        rep = super().report()
        err = self.truth_error()
        if err is not None:
            rep["truth_rel_error"] = err
        cost = self._cost_as(SquaredFeatureCost)
        with torch.no_grad():
            rep["feature_weights"] = {
                f.name: (w / cost.slot_weights().sum()).tolist()
                for f, w in zip(cost.features, cost.feature_weights())
            }
        return rep

    def write_plots(self, out: Path):
        from ..plots import plot_weight_profiles

        files = super().write_plots(out)
        cost = self._cost_as(SquaredFeatureCost)
        with torch.no_grad():
            total = cost.slot_weights().sum()
            fw = {f.name: w / total for f, w in zip(cost.features, cost.feature_weights())}
        steps = {f.name: cost.weight_map(f.name).steps.long() for f in cost.features}
        files["weights"] = str(
            plot_weight_profiles(fw, steps, out / "weights.png", title="learned weights (Σw = 1)")
        )
        return files


class KernelCostModule(KKTModule):
    """Nonparametric RBF-kernel cost (paper Sec. 4) centered on the training demos.

    ``problem``, ``problem_file``, ``tol``, ``nonneg``, ``evaluate_plans``,
    ``plan_options``, ``plots`` and ``robot`` are :class:`KKTModule`'s (``problem.features``
    are not used).

    Args:
        width: the kernel width (state units) when ``widths`` is empty.
        widths: candidate widths for leave-one-demo-out cross-validation (empty: use
            ``width``).
        criterion: ``"trajectory"`` (held-out plan RMSE) or ``"kkt"`` (held-out relative
            KKT residual), see :func:`~torchikkt.kkt.cross_validate_width`.
        order: window order of the kernel input.
        scene_width: augment the kernel with the scene ``y`` at this width (``None``: no).
        alpha_nonneg: solve with ``α ≥ 0`` (PIQP) instead of the closed form.
        reg: relative ridge on ``Ω``.
        orient: ``"curvature"`` or ``"none"`` (see :func:`~torchikkt.kkt.fit_kernel`).
    """

    trainable = False

    def __init__(
        self,
        problem: ProblemSpec | None = None,
        problem_file: str | None = None,
        width: float = 1.0,
        widths: list[float] | None = None,
        criterion: str = "trajectory",
        order: int = 0,
        scene_width: float | None = None,
        alpha_nonneg: bool = False,
        reg: float = 1e-10,
        orient: str = "curvature",
        tol: float = 1e-6,
        nonneg: bool = False,
        evaluate_plans: bool = True,
        plan_options: dict[str, Any] | None = None,
        plots: bool = True,
        robot: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            # lr is unused (the kernel fit is exact); the default passes the lr > 0 check
            problem,
            problem_file,
            tol,
            nonneg,
            1e-2,
            0.0,
            evaluate_plans,
            plan_options,
            plots,
            robot=robot,
        )
        if criterion not in ("trajectory", "kkt"):
            raise ConfigError(f"criterion must be 'trajectory' or 'kkt', got {criterion!r}")
        self.width, self.widths = float(width), [float(w) for w in (widths or [])]
        self.criterion, self.order = criterion, int(order)
        self.scene_width = scene_width
        self.alpha_nonneg, self.reg, self.orient = bool(alpha_nonneg), float(reg), orient

    def build_cost(self, problem: Problem, demos: DemoSet) -> KernelCost:
        return KernelCost(
            demos.x, demos.y, self.width, order=self.order, scene_width=self.scene_width
        )

    def exact_fit(self) -> dict[str, Any]:
        problem, d, _ = self._prepared()
        cost = self._cost_as(KernelCost)
        facts: dict[str, Any] = {}
        if self.widths:
            search = cross_validate_width(
                problem,
                d.x,
                d.y,
                self.widths,
                criterion=self.criterion,
                order=self.order,
                scene_width=self.scene_width,
                tol=self.tol,
                alpha_nonneg=self.alpha_nonneg,
                reg=self.reg,
                orient=self.orient,
                plan_options=self.plan_options,
            )
            cost.set_width(search.best)
            facts["width_table"] = search.table()
            facts["cv"] = search.to_dict()
        res = fit_kernel(
            cost,
            problem,
            tol=self.tol,
            alpha_nonneg=self.alpha_nonneg,
            reg=self.reg,
            orient=self.orient,
        )
        self.fit_result = res
        width = cast(torch.Tensor, cost.width)  # a buffer of KernelCost
        facts.update(
            width=float(width[0]),
            method=res.method,
            omega_loss=res.loss,
            sign=res.sign,
            centers=cost.num_centers,
        )
        return facts

    def initial_guess(self, x0, y):
        return self.cost.initial_guess(x0, y)

    def write_plots(self, out: Path):
        from .plots import plot_alpha

        files = super().write_plots(out)
        files["alpha"] = str(
            plot_alpha(self._cost_as(KernelCost).alpha.detach(), out / "alpha.png")
        )
        return files


class NeuralCostModule(KKTModule):
    """An MLP squared-feature cost plus fixed known terms, trained by Adam on the KKT loss.

    The problem's ``features`` are the fixed known terms (default: a unit acceleration
    term when the list is empty), with weights ``fixed_weights``; they set the cost's scale
    and keep the trivial zero cost out (see :mod:`torchikkt.costs.neural`).

    ``problem``, ``problem_file``, ``tol``, ``nonneg``, ``lr``, ``weight_decay``,
    ``evaluate_plans``, ``plan_options``, ``plots`` and ``robot`` are :class:`KKTModule`'s;
    ``hidden``, ``features``, ``order``, ``activation``, ``structure``, ``scene_inputs``,
    ``init_scale`` and ``seed`` are :class:`~torchikkt.costs.neural.NeuralCost`'s.

    Args:
        fixed_weights: weights of the fixed terms (one value or one per term).
        standardize: standardize the MLP inputs with the training demos' statistics.
    """

    def __init__(
        self,
        problem: ProblemSpec | None = None,
        problem_file: str | None = None,
        hidden: list[int] | None = None,
        features: int = 4,
        order: int = 1,
        activation: str = "tanh",
        structure: str = "mlp",
        scene_inputs: bool = True,
        init_scale: float = 0.1,
        seed: int = 0,
        fixed_weights: float | list[float] = 1.0,
        standardize: bool = True,
        tol: float = 1e-6,
        nonneg: bool = False,
        lr: float = 1e-2,
        weight_decay: float = 0.0,
        evaluate_plans: bool = True,
        plan_options: dict[str, Any] | None = None,
        plots: bool = True,
        robot: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            problem,
            problem_file,
            tol,
            nonneg,
            lr,
            weight_decay,
            evaluate_plans,
            plan_options,
            plots,
            robot=robot,
        )
        self.cost_options: dict[str, Any] = {
            "hidden": tuple(hidden) if hidden is not None else (64, 64),
            "features": features,
            "order": order,
            "activation": activation,
            "structure": structure,
            "scene_inputs": scene_inputs,
            "init_scale": init_scale,
            "seed": seed,
            "fixed_weights": fixed_weights,
        }
        self.standardize = bool(standardize)

    def build_problem(self, demos: DemoSet) -> Problem:
        feats, eqs, ineqs = self._build_terms()
        if not feats:
            from ..problem import Acceleration

            feats = [Acceleration(from_rest=True)]
        return Problem(demos.T, demos.n, feats, eqs, ineqs, scene_dim=demos.p)

    def build_cost(self, problem: Problem, demos: DemoSet) -> NeuralCost:
        cost = NeuralCost(demos.T, demos.n, demos.p, fixed=problem.features, **self.cost_options)
        if self.standardize:
            cost.standardize(demos.x, demos.y)
        return cost

    def on_fit_start(self) -> None:
        super().on_fit_start()
        if "initial_train_kkt_loss" not in self.info and self.global_step == 0:
            self.info["initial_train_kkt_loss"] = float(
                self.full_kkt(self._prepared()[1], self._initial_cost()).mean()
            )

    def _initial_cost(self) -> NeuralCost:
        problem, demos, _ = self._prepared()
        cost = self.build_cost(problem, demos)
        cost.load_state_dict(self._initial_cost_state)
        return cost

    def baseline_cost(self):
        return self._initial_cost()

    def write_plots(self, out: Path):
        from .plots import plot_step_costs

        files = super().write_plots(out)
        cost, demos = self._cost_as(NeuralCost), self._prepared()[1]
        with torch.no_grad():
            sc = cost.step_costs(demos.x, demos.y)
        steps = cast(torch.Tensor, cost.steps)  # a buffer of NeuralCost
        files["step_costs"] = str(plot_step_costs(sc, steps, out / "step_costs.png"))
        return files
