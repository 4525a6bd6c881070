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

The three kinds live in :mod:`torchikkt.train.cost_modules`, the end-of-training
evaluation in :mod:`torchikkt.train.evaluation` (both names also import from here).

At the end of ``fit`` (rank 0) the module plans the scenes of the held-out demos (the
training demos when none are held out) from their start states, compares the plans with the
demos, writes ``report.json`` and PNG plots into the logger's directory and prints a
summary.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import time
from pathlib import Path
from typing import Any, TypeVar

import lightning.pytorch as pl
import torch

from ..config import (
    ProblemSection,
    load_problem_section,
    problem_from_section,
    problem_section,
    resolve_input,
    robot_context,
)
from ..costs.base import Cost
from ..demos import DemoSet
from ..errors import ConfigError
from ..kkt import KKTLoss
from ..problem import Problem, build_term
from ..recipe_usage import check_frames
from ..report import new_report

_C = TypeVar("_C", bound=Cost)

__all__ = ["KKTModule", "ProblemSpec", "demo_mean_guess"]

_MOVED = {
    "EvaluationCallback": ".evaluation",
    "format_report": ".evaluation",
    "LinearCostModule": ".cost_modules",
    "KernelCostModule": ".cost_modules",
    "NeuralCostModule": ".cost_modules",
}
"""Names that lived here before 0.2.0 (the same objects, no deprecation): the evaluation
callback and the three cost kinds have their own modules."""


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
        problem = problem_from_section(
            self.spec, demos.T, demos.n, demos.p, "model.problem", self.context
        )
        if self.context is not None:  # a named frame no term reads is an error
            check_frames(self.context, "model.robot")
        return problem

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
        if demos is not None:  # a moved file: keep the recorded loader options
            saved = dm_args.get("demos")
            dm_args["demos"] = {**saved, "path": demos} if isinstance(saved, dict) else demos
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
        if self.trainable:
            return loss
        # an exactly solved cost trains nothing: Lightning's manual optimization (see
        # automatic_optimization), where returning no loss is the contract; one optimizer
        # step without gradients moves no parameter and counts the step (max_steps,
        # checkpoints and logs every n steps count as for a trained cost)
        optimizers = self.optimizers()
        for opt in optimizers if isinstance(optimizers, list) else [optimizers]:
            opt.step()
        return None

    @property
    def automatic_optimization(self) -> bool:
        """Lightning's optimization mode: automatic (the loss is back-propagated and the
        optimizer stepped) for a cost trained by gradient steps; manual for one solved
        exactly (:attr:`trainable` false), whose training steps only log the loss.

        Lightning's manual mode refuses ``Trainer(gradient_clip_val=...)`` and
        ``accumulate_grad_batches``, which do nothing for an exact fit.

        Setting it is Lightning's switch, as on any module: ``False`` puts a trained cost
        into manual optimization (your ``training_step`` then steps the optimizers);
        whether the cost is trained (:attr:`trainable`) does not change, and an exactly
        solved cost stays manual whatever is set."""
        return bool(self._automatic_optimization) and bool(self.trainable)

    @automatic_optimization.setter
    def automatic_optimization(self, value: bool) -> None:
        self._automatic_optimization = bool(value)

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
                "messages": list(res.messages),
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
        from .evaluation import EvaluationCallback

        callbacks = getattr(self.trainer, "callbacks", None) or []
        if self.trainer is None or any(isinstance(cb, EvaluationCallback) for cb in callbacks):
            return
        # a Trainer built without the callback (Python use): evaluate all the same
        EvaluationCallback().on_fit_end(self.trainer, self)


def _rmse(x: torch.Tensor, ref: torch.Tensor) -> list[float]:
    """Per-trajectory RMSE over steps of the state distance, ``(B,)`` as a list."""
    return (x - ref).pow(2).sum(-1).mean(1).sqrt().tolist()


def __getattr__(name: str) -> Any:
    if name in _MOVED:
        return getattr(importlib.import_module(_MOVED[name], __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
