"""The exceptions torchikkt raises. All derive from :class:`IKKTError`.

Messages say what was expected, what came, and how to fix it.
"""

from __future__ import annotations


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


class MissingDependencyError(IKKTError, ImportError):
    """An optional dependency is not installed (the message names the pip extra)."""
