"""The groups of :class:`~torchikkt.plan.PlanOptions`: one frozen dataclass per concern.

Each group is a frozen dataclass; :meth:`OptionGroup.from_dict` rejects unknown keys (the
message lists the known ones). :class:`~torchikkt.plan.PlanOptions` holds one of each
(``tolerances``, ``penalty``, ``inner``, ``line_search``, ``kkt_polish``, ``convex``) and
keeps every earlier flat name (``PlanOptions(mu_init=0.1)``, ``opts.mu_init``, a recipe's
``plan: {mu_init: 0.1}``) as an alias of a group's field (:data:`FLAT_NAMES`). The tuning
constants that were module globals of the planner are fields here too, each with the
measurements that chose its default; the defaults are the values the planner always used.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from ..errors import ConfigError

__all__ = [
    "FLAT_NAMES",
    "ConvexOptions",
    "InnerSolver",
    "InteriorOptions",
    "LineSearch",
    "OptionGroup",
    "PenaltySchedule",
    "PolishOptions",
    "Tolerances",
]

G = TypeVar("G", bound="OptionGroup")


class OptionGroup:
    """Base of the option groups: construction from a mapping that rejects unknown keys."""

    key: ClassVar[str] = ""
    """The group's name in :class:`~torchikkt.plan.PlanOptions` and in a recipe's ``plan``."""

    @classmethod
    def from_dict(cls: type[G], options: Mapping[str, Any]) -> G:
        """The group from a mapping of its field names (ints become floats where a field is a
        float).

        Raises:
            ConfigError: for a non-mapping or unknown keys (the message lists the known ones).
        """
        if not isinstance(options, Mapping):
            raise ConfigError(
                f"plan options {cls.key} must be a mapping, got {type(options).__name__}"
            )
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(options) - set(fields))
        if unknown:
            names = [f"{cls.key}.{k}" for k in unknown]
            raise ConfigError(f"unknown plan options {names}; known in {cls.key}: {sorted(fields)}")
        values = {k: coerce_number(fields[k].default, v) for k, v in options.items()}
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """The group as a plain dict (:meth:`from_dict` reads it back)."""
        return dataclasses.asdict(self)  # type: ignore[call-overload]


def coerce_number(default: Any, value: Any) -> Any:
    """``value`` as a float where the option's default is a float and ``value`` an int."""
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


@dataclass(frozen=True)
class Tolerances(OptionGroup):
    """When a plan has converged.

    Attributes:
        stationarity: stop when ``‖∇ₓ L(x, λ)‖∞`` is at most this (flat name
            ``tol_stationarity``) ...
        violation: ... and ``max(|h|, max(g, 0))`` is at most this (``tol_violation``). For
            float32 (and lower) plans both are raised to what the dtype can reach,
            ``stationarity_floor ε G`` and ``violation_floor ε X`` (``ε`` its machine
            epsilon, ``G`` the cost's gradient scale, ``X`` the size of states and scenes;
            see ``PlanResult.tolerances``); float64 plans use them as given.
        stationarity_floor: see ``violation``. float32 rounds the gradient of a cost of
            gradient scale ``G`` at about ``ε G`` per term summed, so tighter tolerances are
            noise (measured: float32 stationarity settles at 50-300 ``ε G`` on the arm and
            convex problems).
        violation_floor: see ``violation``.
        infeasible_radius: a scene is ``"infeasible"`` where the minimum-violation problem
            (:mod:`torchikkt.plan.feasibility`) ends at a violation above 10 times
            ``violation`` with ``R = φ / ‖∇φ‖₁`` at least this times ``X = max(1, ‖x‖∞,
            ‖y‖∞)`` (``φ`` the squared violation; the solve stops as soon as it holds): for
            affine constraints no trajectory within ``R`` of its end satisfies them, for
            nonlinear ones it is a stationary point of the violation. Measured at the
            verdict: ``R`` = 2.5e4-6e6 on the infeasible arm scenes (a via point beyond a
            joint limit), 1.1e3-2.1e3 on the iiwa7 with its contact plane out of reach; no
            feasible scene of the ``bench plan`` problems, the FK task's 80 scenes or the
            1022 feasible ones of ``arm_problem(50, 7, batch=1024, seed=1)`` was called
            infeasible.
        infeasible_steps: most damped Newton steps of one minimum-violation solve (0: no
            infeasibility check; such scenes end ``"stalled"`` or ``"max_iterations"``).
        infeasible_tries: most minimum-violation solves per scene (one starts from the
            augmented Lagrangian's iterate after each outer iteration whose violation fell
            by less than ``penalty.violation_decrease``, and where every constraint is
            affine after the first, while the violation stays above 10 times
            ``violation``).
        infeasible_damping: the relative Levenberg-Marquardt damping of those steps (the
            Gauss-Newton matrix of the violation is singular wherever the constraints leave
            directions free).
    """

    key: ClassVar[str] = "tolerances"
    stationarity: float = 1e-9
    violation: float = 1e-10
    stationarity_floor: float = 1e2
    violation_floor: float = 1e2
    infeasible_radius: float = 1e2
    infeasible_steps: int = 30
    infeasible_tries: int = 3
    infeasible_damping: float = 1e-8


@dataclass(frozen=True)
class PenaltySchedule(OptionGroup):
    """The augmented-Lagrangian outer loop: penalty ``μ``, inner tolerances, stalls.

    Attributes:
        max_outer: most augmented-Lagrangian (multiplier update) iterations.
        mu_init: initial penalty ``μ`` (with ``mu_relative``, in units of the ratio of the
            mean diagonal of the cost's Gauss-Newton matrix to the mean squared norm of the
            constraint gradients at the initial guess, which makes it scale-free). The
            default 10 is within 1.7x of the best value on smooth problems (``bench plan``:
            1e3 is best there) and on contact-rich robot tasks (0.1-10 are best; 1e3 takes
            4.6x longer on the door task).
        mu_relative: scale ``mu_init`` as described there.
        mu_factor: factor by which ``μ`` grows.
        mu_max: largest ``μ`` (relative like ``mu_init``).
        violation_decrease: ``μ`` grows unless the violation dropped below this fraction of
            its previous value.
        inner_tol_init: initial inner tolerance on ``‖∇ L_A‖∞`` (tightened by
            ``inner_tol_factor`` per outer iteration, down to the stationarity tolerance).
        inner_tol_factor: see ``inner_tol_init``.
        inner_rtol: the inner loop also stops once ``‖∇ L_A‖∞`` dropped by this factor from
            its value at the start of the outer iteration.
        stall_outer: a scene is "stalled" after this many outer iterations without progress
            at the largest ``μ`` or largest damping.
    """

    key: ClassVar[str] = "penalty"
    max_outer: int = 60
    mu_init: float = 10.0
    mu_relative: bool = True
    mu_factor: float = 10.0
    mu_max: float = 1e9
    violation_decrease: float = 0.25
    inner_tol_init: float = 1e-3
    inner_tol_factor: float = 0.1
    inner_rtol: float = 1e-3
    stall_outer: int = 6


@dataclass(frozen=True)
class InnerSolver(OptionGroup):
    """The damped Gauss-Newton / Newton inner loop and its matrices.

    Attributes:
        max_inner: most Gauss-Newton steps per outer iteration.
        damping_init: initial Levenberg-Marquardt damping, relative to the mean diagonal of
            the Gauss-Newton matrix.
        damping_min: smallest relative damping.
        damping_max: largest relative damping (beyond it the inner loop of a scene stops).
        damping_increase: factor on a failed step (indefinite matrix, failed line search or
            a step size below 0.1).
        damping_decrease: factor on a full step.
        damping_tries: most factorizations of one damped step (the damping rises by
            ``damping_increase`` after each failed one, up to ``damping_max``).
        second_order: the inner loop's matrix. ``True`` (the default): the Gauss-Newton
            matrix plus the second derivatives of nonlinear terms, ``Σ (λ + μ c) ∇²c`` of
            nonlinear constraints and ``2 w φ ∇²φ`` of nonlinear features of a
            :class:`~torchikkt.costs.SquaredFeatureCost` (Newton on the AL function, with
            Levenberg-Marquardt damping raised where that is indefinite). ``False``: pure
            Gauss-Newton everywhere (converges slowly on large-residual or strongly curved
            problems, and its long first steps may end in other local minima). ``"auto"``:
            per scene and step, the Newton matrix where it is positive definite at the
            current damping, else the Gauss-Newton matrix (positive semidefinite by
            construction) instead of raising the damping, its step at most
            ``gn_step_growth`` times the scene's last accepted one; only a scene's first
            step raises the damping until the Newton matrix is definite, and that raise is
            not carried on but remembered: a scene whose Gauss-Newton step left more than
            ``gn_slow`` of its gradient steps with the Newton matrix at that damping
            (decreasing per step) for the rest of the inner loop; after a failed attempt at
            the current damping a scene skips it for ``newton_skip`` steps (fewer steps than
            ``True`` on the FK and door tasks, the same minima). Affine terms have no second
            derivatives, so for them all three are plain Gauss-Newton. For costs without
            residuals the Newton matrix's second derivatives are the constraints' only.
        gn_step_growth: with ``second_order="auto"``, a Gauss-Newton step (taken where the
            Newton matrix is indefinite) is at most this many times as long as the scene's
            last accepted step. Where the Newton matrix is indefinite, the Gauss-Newton model
            ignores the negative curvature and its step can be very long: on a 1-D reach of
            ``sin(x) = 0.3`` from starts near ``π/2`` it jumps a period away into a worse
            local minimum (3 of 9 starts uncapped, 0 with 4 or 10, 1 with 30, where Newton
            finds the near one on all 9). A factor of 4 kept the door's minima too but took
            683 steps on its 8 scenes (10: 354, uncapped: 363, Newton: 414); FK bench rows at
            T = 20 / 30, B = 4 / 8: 70 / 116 steps with 10 and without a cap (Newton:
            145 / 170).
        gn_slow: with ``second_order="auto"``, a scene whose Gauss-Newton step left more
            than this fraction of its gradient (``‖∇ L_A‖∞``) falls back on the Newton matrix
            at its remembered damping (the one its first step needed, decreasing by
            ``damping_decrease`` per step, raised by ``damping_increase`` where that is
            indefinite) for the rest of the inner loop, instead of Gauss-Newton: Gauss-Newton
            converges linearly where the constraints' and the cost's second derivatives
            matter. FK bench rows T = 30 / 20 / 50, B = 8 / 4 / 8: 113 / 75 / 97 steps with
            0.7, 117 / 75 / 105 with 0.5, 180 / 75 / 153 with 0.3, 110 / 78 / 98 with 0.9 and
            112 / 71 / 109 without the fall-back (Newton: 147 / 82 / 177).
        newton_skip: with ``second_order="auto"``, after a failed attempt at the Newton
            matrix at a scene's current damping (indefinite), the scene skips that attempt on
            this many steps, saving a factorization, and the second derivatives where no
            scene of the step needs them. FK bench rows (T = 30 / 20 / 50, with ``gn_slow``
            0.5): 117 / 75 / 105 steps with 1, 128 / 87 / 106 with 2, 127 / 91 / 105 with no
            retry, 126 / 80 / 108 with 0 (an attempt on every step); CPU time lowest with 1.
        curvature_rtol: windows whose weight is below this fraction of the cost's largest
            weight skip their second-order Hessian terms (``Σ w φ ∇²φ``; a Hessian
            approximation of relative size below 1e-12, while the objective and its gradient
            stay exact, so the solution does not move).
        general_hessian: for costs without residuals: ``"dense"`` (exact Hessian from
            ``T n`` Hessian-vector products), ``"banded"`` (exact if the cost couples states
            at most ``cost_order`` steps apart; ``(2 k + 1) n`` products) or ``"auto"``
            (dense up to ``T n = dense_hessian_size``).
        dense_hessian_size: see ``general_hessian``.
        cost_order: block bandwidth of a general cost's Hessian for ``"banded"`` (``None``:
            the largest window order of the problem).
    """

    key: ClassVar[str] = "inner"
    max_inner: int = 50
    damping_init: float = 1e-9
    damping_min: float = 1e-12
    damping_max: float = 1e8
    damping_increase: float = 10.0
    damping_decrease: float = 0.3
    damping_tries: int = 30
    second_order: bool | str = True
    gn_step_growth: float = 10.0
    gn_slow: float = 0.7
    newton_skip: int = 1
    curvature_rtol: float = 1e-12
    general_hessian: str = "auto"
    dense_hessian_size: int = 1500
    cost_order: int | None = None


@dataclass(frozen=True)
class LineSearch(OptionGroup):
    """The backtracking line search on the augmented-Lagrangian merit.

    Attributes:
        armijo: sufficient-decrease constant.
        backtrack: step-size factor.
        max_backtracks: most step halvings per line search.
        tiny_decrease: a step whose predicted decrease ``-∇ᵀ dx`` is at most this times
            ``1 + |L_A|`` is below rounding: the scene's inner loop stops.
        merit_slack: a trial point is accepted with a merit up to this times ``1 + |L_A|``
            above the Armijo line (the rounding of the merit's evaluation).
        trials: step sizes tried per evaluation once a full step failed (``α, α β, …`` in
            one batched evaluation; the largest that passes is taken, as by one-at-a-time
            backtracking, which is ``1``). An evaluation's cost hardly depends on how many
            trajectories it holds at these sizes, so 4 saves most of the backtracking's
            evaluation calls.
    """

    key: ClassVar[str] = "line_search"
    armijo: float = 1e-4
    backtrack: float = 0.5
    max_backtracks: int = 30
    tiny_decrease: float = 1e-15
    merit_slack: float = 1e-13
    trials: int = 4


@dataclass(frozen=True)
class PolishOptions(OptionGroup):
    """The KKT polish (Newton on the KKT conditions with a primal-dual active set).

    Attributes:
        enabled: run the polish (needed for machine-precision multipliers; flat name
            ``polish``).
        start: try the polish once the violation is at most this (or the active set did not
            change in an outer iteration; ``polish_start``).
        iterations: most Newton steps per polish (``polish_iterations``).
        active_tol: inequality rows with ``λ > 0`` after the multiplier update, or with
            ``g > -active_tol``, start the polish in the working set (``polish_active_tol``).
        active_set_changes: most working-set corrections (rows joining because they became
            violated, or leaving with a negative multiplier) per polish
            (``polish_active_set_changes``).
        damped: a scene whose plain Newton polish fails starts the polish once more with
            damped steps where the reduced Hessian is indefinite (an inertia correction),
            before the augmented Lagrangian continues (``polish_damped``).
        exact_hessian: use second derivatives of nonlinear features (of a
            :class:`~torchikkt.costs.SquaredFeatureCost`) and constraints in the polish
            (``exact_polish_hessian``).
        diverged: a scene's polish fails once its KKT residual exceeds this multiple of its
            first one: plain Newton on the KKT conditions may raise the residual by a factor
            of ~100 on its way to a solution, but beyond 1e3 it has left the region where it
            converges (measured on the iiwa7 FK task, 5 seeds x 8 scenes at T = 30 and 50:
            1e8 took 3017 steps in all, 1e3 2657; on the bench's 8 scenes at T = 30, 1e2 took
            191 steps against 1e3's 170: it gives up a scene that would have converged);
            where those fail too the augmented Lagrangian continues instead. This limit
            serves the damped attempt too (on the FK task, with 1e3 for the Newton attempt,
            1e1 and 1e2 there took 1830 and 1304 batched evaluations over 4 seeds at T = 30,
            B = 8 and T = 20, B = 4, against 1e3's 1139).
        diverged_first: the same limit for the plain Newton attempt where a damped one
            follows (``damped``): a 10-fold rise already marks the zig-zag of Newton steps
            through an indefinite region, and the damped attempt is the better bet from there
            (FK task, the 80 scenes of ``bench plan --seeds 5``: 2153 steps with 1e3 here,
            1876 with 1e1, 0 worse than IPOPT either way; 4 seeds at T = 30, B = 8 and
            T = 20, B = 4: 1139 and 1018 batched evaluations).
    """

    key: ClassVar[str] = "kkt_polish"
    enabled: bool = True
    start: float = 1e-2
    iterations: int = 30
    active_tol: float = 0.0
    active_set_changes: int = 20
    damped: bool = True
    exact_hessian: bool = True
    diverged: float = 1e3
    diverged_first: float = 1e1


@dataclass(frozen=True)
class ConvexOptions(OptionGroup):
    """The convex-QP path (:mod:`torchikkt.plan.convex`).

    Attributes:
        mode: ``"auto"``: where every term is affine (:attr:`~torchikkt.problem.Term.affine`)
            and the cost is a :class:`~torchikkt.costs.SquaredFeatureCost` with
            scene-independent weights (a convex QP), solve it by the active-set QP path (one
            banded Cholesky factor per planner, one small dual QP per active-set step)
            instead of the augmented Lagrangian, which stays the fallback where that path
            fails; ``"off"``: always the augmented Lagrangian (flat name ``qp``).
        iterations: most active-set steps per scene before it falls back
            (``qp_iterations``).
        max_rows: most rows of the dense Schur complement (equality rows plus the working
            set): beyond it the dense ``O(rows³)`` dual solves cost more than the augmented
            Lagrangian's banded steps, so a problem with more equality rows does not take the
            QP path, and a scene whose working set would grow beyond it goes to the augmented
            Lagrangian.
        cache_entries: most numbers (``T n`` per inequality row) kept in the cache of the
            columns ``Ĥ⁻¹ g_r`` (8e6: 64 MB); beyond it new columns are computed per step and
            not kept.
        refinements: most consecutive steps that only refine the multipliers of an unchanged
            working set (the dual QP's proximal term ``ε‖ν - ν_old‖²/2`` biases a step by
            ``ε Δν``; a repeat removes it).
    """

    key: ClassVar[str] = "convex"
    mode: str = "auto"
    iterations: int = 30
    max_rows: int = 600
    cache_entries: int = 8_000_000
    refinements: int = 3


@dataclass(frozen=True)
class InteriorOptions(OptionGroup):
    """The primal-dual interior-point method (``PlanOptions(method="interior")``,
    :mod:`torchikkt.plan.interior`).

    Its constants are IPOPT's defaults (Wächter & Biegler 2006), which the FK rows of
    ``bench plan --suite fk`` were measured with.

    Attributes:
        mu_init: the first barrier parameter ``μ``.
        mu_linear: ``μ`` falls to ``max(μ_min, min(mu_linear μ, μ^mu_power))`` once the
            barrier problem is solved to ``barrier_tol μ`` ...
        mu_power: ... (``μ_min``: a tenth of the smaller tolerance).
        barrier_tol: see ``mu_linear``.
        tau_min: the fraction to the boundary is ``max(tau_min, 1 - μ)``.
        bound_push: initial slacks are at least this times ``max(1, |g|)`` (rows violated or
            nearly active at the start begin inside).
        z_init: the initial multipliers of the inequality rows (at least; given multipliers
            above it are kept). IPOPT's 1 rather than the centred ``μ / s``: with it the plans
            follow IPOPT's iterates (the same step counts on most FK scenes) and end in its
            local minima; with ``μ / s`` one UR5e scene of 8 (T = 20, wide) ended in a minimum
            2.6 times IPOPT's.
        max_backtracks: most step halvings of the filter line search; a scene whose search
            fails goes on with the augmented Lagrangian (from its start).
        polish: try the KKT polish (:mod:`torchikkt.plan.polish`) from the iterate once
            ``μ`` is at most ``polish_mu``, on the rows with ``z > s``. Off by default: the
            barrier iterations reach the tolerances themselves (their multipliers on rows with
            ``z < s`` set to 0 where the stationarity holds without them), and on the iiwa7
            FK task (T = 20, 8 scenes) the polish's Newton steps cost more than the barrier
            problems they save: 404 steps with it, 363 without (IPOPT: 369). Plans below
            float64 (float32) always try it where the barrier iterates meet the (raised)
            tolerances: those lie ``O(μ)`` inside the active rows (on the convex test problem
            2.5e-3 from the float64 plan without it; the augmented Lagrangian's: 3e-8).
        polish_mu: see ``polish``.
    """

    key: ClassVar[str] = "interior"
    mu_init: float = 0.1
    mu_linear: float = 0.2
    mu_power: float = 1.5
    barrier_tol: float = 10.0
    tau_min: float = 0.99
    bound_push: float = 1e-2
    z_init: float = 1.0
    max_backtracks: int = 30
    polish: bool = False
    polish_mu: float = 1e-6


GROUPS: tuple[type[OptionGroup], ...] = (
    Tolerances,
    PenaltySchedule,
    InnerSolver,
    LineSearch,
    PolishOptions,
    ConvexOptions,
    InteriorOptions,
)
"""The option groups in the order :class:`~torchikkt.plan.PlanOptions` holds them."""

FLAT_NAMES: dict[str, tuple[str, str]] = {
    "tol_stationarity": ("tolerances", "stationarity"),
    "tol_violation": ("tolerances", "violation"),
    "max_outer": ("penalty", "max_outer"),
    "mu_init": ("penalty", "mu_init"),
    "mu_relative": ("penalty", "mu_relative"),
    "mu_factor": ("penalty", "mu_factor"),
    "mu_max": ("penalty", "mu_max"),
    "violation_decrease": ("penalty", "violation_decrease"),
    "inner_tol_init": ("penalty", "inner_tol_init"),
    "inner_tol_factor": ("penalty", "inner_tol_factor"),
    "inner_rtol": ("penalty", "inner_rtol"),
    "stall_outer": ("penalty", "stall_outer"),
    "max_inner": ("inner", "max_inner"),
    "damping_init": ("inner", "damping_init"),
    "damping_min": ("inner", "damping_min"),
    "damping_max": ("inner", "damping_max"),
    "damping_increase": ("inner", "damping_increase"),
    "damping_decrease": ("inner", "damping_decrease"),
    "second_order": ("inner", "second_order"),
    "general_hessian": ("inner", "general_hessian"),
    "cost_order": ("inner", "cost_order"),
    "armijo": ("line_search", "armijo"),
    "backtrack": ("line_search", "backtrack"),
    "max_backtracks": ("line_search", "max_backtracks"),
    "polish": ("kkt_polish", "enabled"),
    "polish_start": ("kkt_polish", "start"),
    "polish_iterations": ("kkt_polish", "iterations"),
    "polish_active_tol": ("kkt_polish", "active_tol"),
    "polish_active_set_changes": ("kkt_polish", "active_set_changes"),
    "polish_damped": ("kkt_polish", "damped"),
    "exact_polish_hessian": ("kkt_polish", "exact_hessian"),
    "qp": ("convex", "mode"),
    "qp_iterations": ("convex", "iterations"),
}
"""The flat option names of earlier versions (constructor keywords, attributes and recipe
keys of :class:`~torchikkt.plan.PlanOptions`, all still accepted) and the group field each
names: ``name -> (group, field)``."""
