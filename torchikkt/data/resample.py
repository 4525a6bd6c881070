"""From raw recorded demos of any length to a validated :class:`~torchikkt.DemoSet`.

Every loader of :mod:`torchikkt.data` first reads each demonstration into a :class:`RawDemo`
(states of its own length ``L_d``, optional times, scene parameters) and then calls
:func:`assemble`, which checks that the demos agree, applies the unit scales and brings them
to a common horizon ``T``.

Resampling
----------
With ``T=None`` nothing is resampled: all demos must have the same number of samples, and
their time columns (if any) must be uniformly spaced with one common step, which becomes
``dt``. With an integer ``T`` every demo is resampled to ``T + 1`` samples by piecewise
linear interpolation of each state coordinate (:func:`interpolate`), in one of two modes:

``"normalized"`` (the default)
    Each demo's own time axis is mapped to ``[0, 1]`` (``s = (t - t_0) / (t_end - t_0)``,
    with ``t`` the time column, or the sample index when there is none) and sampled at
    ``s_k = k / T``. Every demo keeps its start and its end; non-uniform sampling is
    respected. The set's ``dt`` is the mean demo duration divided by ``T`` (``None`` when
    the duration is unknown: no time column and no ``dt`` given).

``"time"``
    All demos are sampled on one grid in actual time, ``t_k = t_0 + k h`` with
    ``h = (longest duration) / T``, so relative timing is kept: a demo that ends earlier
    holds its final state until ``t_T``. ``dt = h``. Needs times (a time column or ``dt``).

Units
-----
``scale`` multiplies the states (one factor, or one per state dimension, e.g. ``0.001`` for
mm -> m), ``y_scale`` the scene parameters and ``time_scale`` the times (and ``dt``), before
resampling.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch

from ..demos import DemoSet
from ..errors import (
    ConfigError,
    DemoValidationError,
    IKKTError,
    MissingDependencyError,
    NonFiniteError,
)
from .outliers import check_outliers_flag, reject_outliers

__all__ = [
    "RESAMPLE_MODES",
    "MissingDependencyError",
    "RawDemo",
    "assemble",
    "consistency_problems",
    "interpolate",
    "natural_key",
    "resample_demos",
    "uniform_step",
]

RESAMPLE_MODES = ("normalized", "time")
"""The values of the ``resample`` option."""

_UNIFORM_RTOL = 1e-6


def natural_key(text: str) -> list:
    """Sort key that orders embedded integers numerically (``demo_2`` before ``demo_10``)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


@dataclass
class RawDemo:
    """One demonstration as read from a file, before resampling.

    Attributes:
        name: Demo name (a file stem or an HDF5 group name).
        x: ``(L, n)`` states, float32 or float64.
        t: ``(L,)`` strictly increasing times in the file's unit, or ``None``.
        y: ``(p,)`` scene parameters.
        source: Where it came from, for messages (``"a.csv"``, ``"f.h5:data/demo_3"``).
    """

    name: str
    x: np.ndarray
    t: np.ndarray | None = None
    y: np.ndarray = field(default_factory=lambda: np.zeros(0))
    source: str = ""

    @property
    def length(self) -> int:
        """Number of samples ``L``."""
        return int(self.x.shape[0])


def uniform_step(t: np.ndarray) -> float | None:
    """The step of a uniformly spaced time axis, or ``None`` when it is not uniform.

    The step is ``t_1 - t_0`` when ``t_0 + k (t_1 - t_0)`` reproduces ``t`` exactly (this makes
    files written from a ``dt`` read back with the very same ``dt``), else
    ``(t_end - t_0) / (L - 1)`` when every step is within a relative ``1e-6`` of it.

    Args:
        t: ``(L,)`` increasing times, ``L >= 2``.

    Returns:
        The step, or ``None``.
    """
    t = np.asarray(t, dtype=np.float64)
    k = np.arange(t.shape[0], dtype=np.float64)
    first = float(t[1] - t[0])
    if np.array_equal(t[0] + k * first, t):
        return first
    step = float(t[-1] - t[0]) / (t.shape[0] - 1)
    if np.all(np.abs(np.diff(t) - step) <= _UNIFORM_RTOL * abs(step)):
        return step
    return None


def interpolate(x: np.ndarray, t: np.ndarray, t_new: np.ndarray) -> np.ndarray:
    """Piecewise linear interpolation of each coordinate; values beyond the ends are held.

    Args:
        x: ``(L, n)`` samples.
        t: ``(L,)`` strictly increasing sample times.
        t_new: ``(M,)`` query times.

    Returns:
        ``(M, n)`` float64.
    """
    x = np.asarray(x, dtype=np.float64)
    return np.stack([np.interp(t_new, t, x[:, j]) for j in range(x.shape[1])], axis=1)


def _check_scale(value, name: str, size: int | None) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, bool):
        raise ConfigError(f"{name} must be a positive number or one per dimension, got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(
            f"{name} must be a positive number or one per dimension, got {value!r}"
        ) from None
    if arr.ndim > 1 or (arr.ndim == 1 and (size is None or arr.shape[0] != size)):
        want = "a number" if size is None else f"a number or {size} numbers"
        raise ConfigError(f"{name} must be {want}, got shape {arr.shape}")
    if not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
        raise ConfigError(f"{name} must be positive and finite, got {arr.tolist()}")
    return arr


def consistency_problems(raws: Sequence[RawDemo]) -> list[tuple[type[IKKTError], str]]:
    """Disagreements between demos that no resampling can fix.

    Args:
        raws: The demos.

    Returns:
        ``(error class, message)`` pairs, empty when the demos agree on the state size ``n``
        (at least 1) and the scene size ``p``, have at least two samples each, unique names, and are
        finite.
    """
    out: list[tuple[type[IKKTError], str]] = []
    if not raws:
        return [(DemoValidationError, "no demonstrations found")]
    first = raws[0]
    for r in raws:
        if r.x.ndim != 2 or r.x.shape[1] < 1:
            out.append(
                (
                    DemoValidationError,
                    f"{r.source or r.name}: holds no state dimensions (shape "
                    f"{list(r.x.shape)}); a demo needs at least one state column",
                )
            )
            continue
        if r.length < 2:
            out.append(
                (
                    DemoValidationError,
                    f"{r.source or r.name}: a demo needs at least 2 samples (x_0 and x_1), got "
                    f"{r.length}",
                )
            )
        if r.x.shape[1] != first.x.shape[1]:
            out.append(
                (
                    DemoValidationError,
                    f"{r.source or r.name}: has n = {r.x.shape[1]} state columns, but "
                    f"{first.source or first.name} has {first.x.shape[1]}; all demos need the "
                    "same state dimensions",
                )
            )
        if r.y.shape[0] != first.y.shape[0]:
            out.append(
                (
                    DemoValidationError,
                    f"{r.source or r.name}: has p = {r.y.shape[0]} scene parameters, but "
                    f"{first.source or first.name} has {first.y.shape[0]}",
                )
            )
        if not np.all(np.isfinite(r.x)) or not np.all(np.isfinite(r.y)):
            out.append((NonFiniteError, f"{r.source or r.name}: holds NaN or inf values"))
        if r.t is not None and r.t.shape[0] != r.length:
            out.append(
                (
                    DemoValidationError,
                    f"{r.source or r.name}: {r.t.shape[0]} times for {r.length} samples",
                )
            )
    names = [r.name for r in raws]
    dups = sorted({nm for nm in names if names.count(nm) > 1})
    if dups:
        out.append((DemoValidationError, f"demo names are not unique: {dups}"))
    return out


def _times(r: RawDemo, dt: float | None, time_scale: float) -> np.ndarray | None:
    if r.t is not None:
        return np.asarray(r.t, dtype=np.float64) * time_scale
    if dt is not None:
        return np.arange(r.length, dtype=np.float64) * (dt * time_scale)
    return None


def assemble(
    raws: Sequence[RawDemo],
    *,
    T: int | None = None,
    resample: str = "normalized",
    dt: float | None = None,
    scale: float | Sequence[float] = 1.0,
    y_scale: float | Sequence[float] = 1.0,
    time_scale: float = 1.0,
    y_fields: Sequence[tuple[str, int]] = (),
    x_names: Sequence[str] | None = None,
    dtype: torch.dtype | None = None,
    names: bool = True,
    check_outliers: bool = True,
) -> DemoSet:
    """Check, scale and resample raw demos into a :class:`DemoSet` (see the module docstring).

    Args:
        raws: The demos, in order.
        T: Common horizon (``T + 1`` samples per demo), or ``None`` for no resampling.
        resample: ``"normalized"`` or ``"time"`` (only used when ``T`` is given).
        dt: Time step of demos without times (in the file's time unit); ``None``: unknown.
        scale: Factor on the states, a number or ``(n,)``.
        y_scale: Factor on the scene parameters, a number or ``(p,)``.
        time_scale: Factor on the times (e.g. ``1e-3`` for milliseconds).
        y_fields: Named column slices of ``y`` (see :class:`~torchikkt.DemoSet`).
        x_names: Names of the state dimensions, or ``None``.
        dtype: ``torch.float32`` / ``torch.float64``; ``None`` keeps the common dtype of the
            raw states when they are not resampled, else float64.
        names: Keep the demo names (``False``: the set gets ``names=None``).
        check_outliers: Refuse a sample far from its neighbours in value or velocity (a
            glitch; :mod:`torchikkt.data.outliers`), checked on the samples as read;
            ``False``: the opt-out for motions that really jump.

    Returns:
        The :class:`DemoSet`.

    Raises:
        DemoValidationError: the demos disagree on ``n`` or ``p``, have different lengths
            with ``T=None``, non-uniform or different time steps with ``T=None``, or
            ``"time"`` resampling lacks times.
        NonFiniteError: a demo holds NaN or inf.
        DemoOutlierError: a demo holds an outlier (names the demo, step and value).
        ConfigError: a bad option (``T``, ``resample``, a scale, ``dt``).
    """
    problems = consistency_problems(raws)
    if problems:
        cls, msg = problems[0]
        more = f" ({len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise cls(msg + more)
    dt = _check_options(T, resample, dt)
    if check_outliers_flag(check_outliers):
        reject_outliers([r.x for r in raws], labels=[_label(d, r) for d, r in enumerate(raws)])
    n = raws[0].x.shape[1]
    p = raws[0].y.shape[0]
    sx = _check_scale(scale, "scale", n)
    sy = _check_scale(y_scale, "y_scale", p)
    st = float(_check_scale(time_scale, "time_scale", None))
    times = [_times(r, dt, st) for r in raws]
    label = [r.source or r.name for r in raws]
    base = None
    if T is None:
        x, set_dt, base = _stack_as_recorded(raws, times, label, sx)
    elif resample == "normalized":
        x, set_dt = _resample_normalized(raws, times, int(T), sx)
    else:
        x, set_dt = _resample_time(raws, times, label, int(T), sx)
    y = _stack_scene(raws, sy) if p else None
    if dtype is None:
        dtype = torch.float32 if base == np.float32 else torch.float64
    xt = torch.as_tensor(np.ascontiguousarray(x)).to(dtype)
    yt = None if y is None else torch.as_tensor(np.ascontiguousarray(y)).to(dtype)
    return DemoSet(
        xt,
        yt,  # type: ignore[arg-type]  # None means p = 0
        dt=set_dt,
        names=tuple(r.name for r in raws) if names else None,
        y_fields=tuple(y_fields),
        x_names=None if x_names is None else tuple(x_names),
    )


def _label(d: int, r: RawDemo) -> str:
    """``demo d ('name', source)`` for messages."""
    where = f", {r.source}" if r.source and r.source != r.name else ""
    return f"demo {d} ({r.name!r}{where})"


def _check_options(T: int | None, resample: str, dt: float | None) -> float | None:
    """Check ``resample``, ``T`` and ``dt``; return ``dt`` as a float (or ``None``)."""
    if resample not in RESAMPLE_MODES:
        raise ConfigError(f"resample must be one of {RESAMPLE_MODES}, got {resample!r}")
    if T is not None and (isinstance(T, bool) or not isinstance(T, numbers.Integral) or T < 1):
        raise ConfigError(f"T must be an int >= 1 or None, got {T!r}")
    if dt is None:
        return None
    if (
        isinstance(dt, bool)
        or not isinstance(dt, numbers.Real)
        or not (math.isfinite(dt) and dt > 0)
    ):
        raise ConfigError(f"dt must be a positive number or None, got {dt!r}")
    return float(dt)


def _common_step(times: list[np.ndarray | None], label: list[str]) -> float | None:
    """The one uniform time step of demos kept as recorded (``None``: no demo has times)."""
    if not any(tt is not None for tt in times):
        return None
    steps = []
    for tt, lab in zip(times, label):
        if tt is None:
            raise DemoValidationError(
                f"{lab}: has no times while other demos do; give every demo a time "
                "column, or pass T=... to resample"
            )
        step = uniform_step(tt)
        if step is None:
            raise DemoValidationError(
                f"{lab}: the times are not uniformly spaced; pass T=... to resample "
                "them onto a uniform grid"
            )
        steps.append(step)
    set_dt = steps[0]
    if any(abs(s - set_dt) > _UNIFORM_RTOL * set_dt for s in steps):
        i = int(np.argmax([abs(s - set_dt) for s in steps]))
        raise DemoValidationError(
            f"demos have different time steps ({set_dt:.6g} in {label[0]}, "
            f"{steps[i]:.6g} in {label[i]}); pass T=... to resample them "
            "(normalized time)"
        )
    return set_dt


def _stack_as_recorded(raws: Sequence[RawDemo], times, label, sx: np.ndarray):
    """``T=None``: the demos side by side as they are, ``(x, dt, the kept numpy dtype)``."""
    lengths = sorted({r.length for r in raws})
    if len(lengths) > 1:
        short = min(raws, key=lambda r: r.length)
        long = max(raws, key=lambda r: r.length)
        raise DemoValidationError(
            f"demos have different lengths ({short.length} samples in "
            f"{short.source or short.name}, {long.length} in {long.source or long.name}); "
            "pass T=... to resample them to a common horizon"
        )
    set_dt = _common_step(times, label)
    same = all(r.x.dtype == raws[0].x.dtype for r in raws)
    base = raws[0].x.dtype if same and raws[0].x.dtype in (np.float32, np.float64) else None
    if np.all(sx == 1.0) and base is not None:
        x = np.stack([r.x for r in raws])
    else:
        x = np.stack([np.asarray(r.x, dtype=np.float64) * sx for r in raws])
    return x, set_dt, base


def _resample_normalized(raws: Sequence[RawDemo], times, T: int, sx: np.ndarray):
    """Each demo at ``T + 1`` evenly spaced points of its own duration: ``(x, dt)``."""
    out = []
    durations = []
    for r, tt in zip(raws, times):
        axis = tt if tt is not None else np.arange(r.length, dtype=np.float64)
        span = float(axis[-1] - axis[0])
        if r.length == T + 1 and (tt is None or uniform_step(tt) is not None):
            # already on the target grid: keep the samples bit for bit
            out.append(np.asarray(r.x, dtype=np.float64) * sx)
        else:
            s = (axis - axis[0]) / span
            out.append(interpolate(r.x, s, np.linspace(0.0, 1.0, T + 1)) * sx)
        durations.append(span if tt is not None else None)
    set_dt = None
    if all(d is not None for d in durations):
        set_dt = float(np.mean(cast(list[float], durations))) / T
    return np.stack(out), set_dt


def _resample_time(raws: Sequence[RawDemo], times, label, T: int, sx: np.ndarray):
    """Every demo on one grid of ``T`` steps over the longest duration: ``(x, dt)``."""
    missing = [lab for tt, lab in zip(times, label) if tt is None]
    if missing:
        raise DemoValidationError(
            f"resample='time' needs times, but {missing[0]} has none; give a time "
            "column or pass dt=..., or use resample='normalized'"
        )
    span = max(float(tt[-1] - tt[0]) for tt in times)
    h = span / T
    grid = np.arange(T + 1, dtype=np.float64) * h
    x = np.stack([interpolate(r.x, tt - tt[0], grid) * sx for r, tt in zip(raws, times)])
    return x, h


def _stack_scene(raws: Sequence[RawDemo], sy: np.ndarray) -> np.ndarray:
    """The scene vectors ``(D, p)``, scaled (their dtype kept when not scaled)."""
    y = np.stack([np.asarray(r.y, dtype=np.float64) * sy for r in raws])
    if np.all(sy == 1.0):
        same_y = all(r.y.dtype == raws[0].y.dtype for r in raws)
        if same_y and raws[0].y.dtype in (np.float32, np.float64):
            y = np.stack([r.y for r in raws])
    return y


def resample_demos(demos: DemoSet, T: int) -> DemoSet:
    """Resample a :class:`DemoSet` to horizon ``T`` (linear, normalized time).

    The demos of a set share one uniform time step, so normalized and actual time agree: each
    demo is interpolated at ``T + 1`` evenly spaced points from ``x_0`` to ``x_T``; ``dt``
    becomes ``dt * T_old / T``.

    Args:
        demos: The set, ``x`` of shape ``(D, T_old + 1, n)``.
        T: New horizon, ``>= 1``.

    Returns:
        A float64 or float32 (as ``demos``) :class:`DemoSet` with ``x`` of shape
        ``(D, T + 1, n)``; names, ``y``, ``y_fields`` and ``x_names`` are kept.

    Raises:
        ConfigError: ``T`` is not an int ``>= 1``.
    """
    if isinstance(T, bool) or not isinstance(T, numbers.Integral) or T < 1:
        raise ConfigError(f"T must be an int >= 1, got {T!r}")
    T = int(T)
    if T == demos.T:
        return demos
    src = demos.x.detach().cpu().to(torch.float64).numpy()
    s = np.linspace(0.0, 1.0, demos.T + 1)
    q = np.linspace(0.0, 1.0, T + 1)
    x = np.stack([interpolate(xd, s, q) for xd in src])
    return DemoSet(
        torch.as_tensor(x).to(dtype=demos.dtype, device=demos.device),
        demos.y,
        dt=None if demos.dt is None else demos.dt * demos.T / T,
        names=demos.names,
        y_fields=demos.y_fields,
        x_names=demos.x_names,
    )
