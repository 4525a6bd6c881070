"""The exceptions torchikkt raises. All derive from :class:`IKKTError`.

Messages say what was expected, what came, and how to fix it.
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


def one_line_error(prog: str, err: BaseException) -> str:
    """``PROG: error: MESSAGE`` on one line (OS errors name the path and the reason)."""
    if isinstance(err, OSError) and not isinstance(err, IKKTError) and err.strerror:
        text = f"{err.strerror}: {err.filename!r}" if err.filename else err.strerror
    else:
        text = str(err) or type(err).__name__
    return f"{prog}: error: {' '.join(text.split())}"
