"""The three cost kinds of the Lightning front end: linear weight maps, the kernel cost, the
neural cost (each a :class:`~torchikkt.train.module.KKTModule`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import torch

from ..config import (
    build_weighted_cost,
    truth_rel_error,
    truth_weights,
)
from ..costs.kernel import KernelCost
from ..costs.neural import NeuralCost
from ..costs.squared import SquaredFeatureCost
from ..demos import DemoSet
from ..errors import ConfigError
from ..fit_options import FitOptions
from ..kkt import cross_validate_width, fit_kernel, fit_linear
from ..problem import Problem
from .module import KKTModule, ProblemSpec

__all__ = ["KernelCostModule", "LinearCostModule", "NeuralCostModule"]


# ------------------------------------------------------------------------------------------
# the three cost kinds
# ------------------------------------------------------------------------------------------


class LinearCostModule(KKTModule):
    """Squared features with weight maps; exact QP (``solve_exact``) or Adam.

    The other keyword arguments (``tol``, ``nonneg``, ``lr``, ``weight_decay``,
    ``evaluate_plans``, ``plan_options``, ``plots``, ``robot``) are :class:`KKTModule`'s
    (``**kwargs``: LightningCLI reads them from its signature); ``tol`` and ``nonneg`` are
    the exact fit's too.

    Args:
        problem: as for :class:`KKTModule`.
        problem_file: as for :class:`KKTModule`.
        weights: a weight map name / dict for every feature, or a mapping feature name ->
            map with an optional ``default`` (the recipe ``weights`` section).
        solve_exact: run :func:`~torchikkt.kkt.fit_linear` in ``on_fit_start``; the
            training steps then only log the loss.
        fit_options: the exact fit's :class:`~torchikkt.kkt.FitOptions` (the keys of a
            recipe's ``fit:`` section: ``min_weight``, ``fixed_weights``, ``eps``, ...);
            ``method``, ``sparsity``, ``gamma``, ``p``, ``relevance``, ``tol`` and
            ``nonneg``, where given, override it.
        method: ``FitOptions.method`` (None: from
            ``fit_options``, default ``"joint"``).
        sparsity: ``FitOptions.sparsity`` (None: from ``fit_options``, default none).
        gamma: ``FitOptions.gamma`` (None: from ``fit_options``, default 0).
        p: ``FitOptions.p`` (None: from ``fit_options``, default 3).
        relevance: ``FitOptions.relevance`` (None: from ``fit_options``, default 1e-6).
        truth: hidden weights per feature (one value or one per active step) to report the
            relative error of the learned weights (``Σw = 1`` both).
    """

    def __init__(
        self,
        problem: ProblemSpec | None = None,
        problem_file: str | None = None,
        weights: str | dict[str, Any] = "direct",
        solve_exact: bool = True,
        fit_options: FitOptions | None = None,
        method: str | None = None,
        sparsity: str | None = None,
        gamma: float | None = None,
        p: float | None = None,
        relevance: float | None = None,
        truth: dict[str, float | list[float]] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(problem, problem_file, **kwargs)
        self.weights_spec = weights
        self.solve_exact = bool(solve_exact)
        self.trainable = not self.solve_exact
        # one FitOptions: the given options, the flat keys over them, the module's tol and
        # nonneg (those of its KKT loss) over both
        given = {"method": method, "sparsity": sparsity, "gamma": gamma, "p": p}
        given.update(relevance=relevance, tol=self.tol, nonneg=self.nonneg)
        self.fit_options: FitOptions = FitOptions.resolve(
            fit_options, given, where="LinearCostModule"
        )
        if fit_options is not None:
            # plain data in the checkpoint: it loads with weights_only=True
            self.hparams["fit_options"] = FitOptions.coerce(fit_options).to_dict()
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
        # KKTModule's keywords listed, not **kwargs: the kernel fit is exact and takes no lr
        # or weight_decay, which **kwargs would make recipe keys that do nothing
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

    ``hidden``, ``features``, ``order``, ``activation``, ``structure``, ``scene_inputs``,
    ``init_scale`` and ``seed`` are :class:`~torchikkt.costs.neural.NeuralCost`'s; the
    other keyword arguments (``tol``, ``nonneg``, ``lr``, ``weight_decay``,
    ``evaluate_plans``, ``plan_options``, ``plots``, ``robot``) are :class:`KKTModule`'s
    (``**kwargs``: LightningCLI reads them from its signature).

    Args:
        problem: as for :class:`KKTModule`.
        problem_file: as for :class:`KKTModule`.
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
        **kwargs: Any,
    ) -> None:
        super().__init__(problem, problem_file, **kwargs)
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
