"""The exceptions and warnings torchikkt raises.

Every exception derives from :class:`IKKTError`, every warning from :class:`IKKTWarning`
(a :class:`UserWarning`). Messages say what was expected, what came, and how to fix it.

The warnings were defined beside the code that issues them before 0.2.0; their old import
paths (``torchikkt.kkt.minima.FlatCostWarning``, ``torchikkt.plan.PlanNotConvergedWarning``,
...) re-import these classes, so both names are the same class object and catching or
filtering either works without a deprecation.
"""

from __future__ import annotations

from typing import Any


class IKKTError(Exception):
    """Base class of every error raised by torchikkt."""


class ShapeError(IKKTError, ValueError):
    """A tensor or array has the wrong shape or dtype."""


class NonFiniteError(IKKTError, ValueError):
    """An input holds NaN or inf."""


class DemoValidationError(IKKTError, ValueError):
    """A demonstration set is malformed (names the field and the demo)."""


class DemoOutlierError(DemoValidationError):
    """A demo sample is far from its neighbours in value or velocity (a glitch): names the
    demo, the step, the dimension and the value (:mod:`torchikkt.data.outliers`)."""


class ConstraintViolationError(IKKTError, ValueError):
    """Demonstrations violate the equality constraints beyond tolerance."""


class DegenerateFeaturesError(IKKTError, ValueError):
    """The features carry no information (e.g. all zero on every demo)."""


class QPSolveError(IKKTError, RuntimeError):
    """The quadratic program of the exact fit failed or is infeasible."""


class FitError(IKKTError, RuntimeError):
    """An iterative fit found no usable starting point or solution (e.g. no converged plan)."""


class ConfigError(IKKTError, ValueError):
    """A configuration file has unknown keys or bad values."""


class SchemaError(IKKTError, ValueError):
    """A saved file does not follow the documented schema."""


class UnsafeFileError(SchemaError):
    """A file holds pickled objects outside the library's allow-list (code a pickle would
    run, or classes torchikkt never writes): it is refused unread."""


class PlanNotConvergedError(IKKTError, RuntimeError):
    """Planning did not converge where a converged plan was required."""


class RobotModelError(IKKTError, ValueError):
    """A robot model cannot be loaded or is used with a wrong link, joint or joint vector."""


class MissingDependencyError(IKKTError, ImportError):
    """An optional dependency (an extra of the package) is not installed; the message says
    which ``pip install`` brings it."""


class OutputPathError(IKKTError, OSError):
    """An output path cannot be written (its folder is a file, it is not writable, another
    run holds it, or it would overwrite a file torchikkt did not make)."""


class InputFileError(IKKTError, FileNotFoundError):
    """An input file (recipe, demos, cost, checkpoint) is missing or is a folder."""


class UnidentifiableParametersError(IKKTError, ValueError):
    """The demos do not determine some combination of the constraint parameters
    (:func:`torchikkt.kkt.fit_joint`).

    Attributes:
        result: the ``JointFitResult`` (one point of the solution set).
    """

    def __init__(self, message: str, result: Any = None) -> None:
        super().__init__(message)
        self.result = result


class UnsupportedAnalyticForm(Exception):
    """Internal signal: a frame (or term configuration) has no analytic derivative form.

    Raised and caught inside :mod:`torchikkt.robot.derivatives` and its callers, which then
    fall back to the generic ``torch.func`` path; it never reaches a user. Not an
    :class:`IKKTError` because it reports no fault. ``torchikkt.robot.derivatives.Unsupported``
    is this class.
    """


# --- warnings ---------------------------------------------------------------------------


class IKKTWarning(UserWarning):
    """Base class of every warning issued by torchikkt."""


class PlanNotConvergedWarning(IKKTWarning):
    """:func:`~torchikkt.plan.plan` stopped before reaching its tolerances on some scene."""


class FlatCostWarning(IKKTWarning):
    """A demo is stationary for the learned cost but not an isolated minimum
    (:mod:`torchikkt.kkt.minima`). The exact fit's message names the fix as options: a
    floor (``min_weight``) or a fixed weight (``fixed_weights``) of a transition feature
    (:mod:`torchikkt.kkt.weight_bounds`)."""


class PoorFitWarning(IKKTWarning):
    """The QP is solved ("optimal"), but no weights of these features make the demos
    (near-)stationary: the weighted feature gradients do not cancel on the demos.

    The ratio is ``‖Σ_i w_i g_i + J̃ᵀλ‖ / Σ_i w_i ‖g_i‖`` over all demos (0 for exact
    demos, about 0.5 for pure noise). Typical causes: noisy demos (try
    :func:`~torchikkt.kkt.fit_gls`), a missing feature, or wrong constraints.
    """


class UnidentifiableParametersWarning(IKKTWarning):
    """``fit_joint(..., unidentifiable="warn")``: some parameter combination is free."""


class RankDeficientWarning(IKKTWarning):
    """The active constraints of a demo are linearly dependent."""


class StartFromRestWarning(IKKTWarning):
    """An :class:`~torchikkt.problem.Acceleration` active at step 1 without ``from_rest``
    said explicitly."""


class ViewerWarning(IKKTWarning):
    """Something of the scene could not be drawn by :mod:`torchikkt.viz` (a mesh file
    missing or unreadable; the 3-D page of a run skipped without meshcat)."""


def one_line_error(prog: str, err: BaseException) -> str:
    """``PROG: error: MESSAGE`` on one line (OS errors name the path and the reason)."""
    if isinstance(err, OSError) and not isinstance(err, IKKTError) and err.strerror:
        text = f"{err.strerror}: {err.filename!r}" if err.filename else err.strerror
    else:
        text = str(err) or type(err).__name__
    return f"{prog}: error: {' '.join(text.split())}"
