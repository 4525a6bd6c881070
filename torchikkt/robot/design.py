"""Feature and constraint design from demonstrations (Sec. 3.4, Eq. 19).

Candidate terms are evaluated on all demonstrations. A term whose value is the
same on every demo at every active step — ``φ(x̂_t^{(1)}, ŷ^{(1)}) = … =
φ(x̂_t^{(D)}, ŷ^{(D)})`` up to ``tol`` — is proposed as an equality constraint
``h = φ - φ̄ = 0``; the others stay cost features. The table is a proposal for
the user to read and edit (:meth:`DesignTable.to_dict` is YAML-ready).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch

from ..errors import ConfigError, ShapeError
from ..problem.terms import Term

EQUALITY = "equality"
COST = "cost"


@dataclass(frozen=True)
class DesignRow:
    """One candidate term.

    Attributes:
        name: term name.
        kind: term class name.
        dim: output size ``m``.
        steps: number of active steps ``R``.
        spread: ``max`` over steps and entries of ``max_d φ - min_d φ``.
        scale: ``max |φ|`` over demos, steps and entries.
        role: ``"equality"`` (spread ≤ tol) or ``"cost"``.
        equal_steps: active steps on which the demos agree (spread ≤ tol), a hint
            for time-point constraints such as a contact at a given step.
    """

    name: str
    kind: str
    dim: int
    steps: int
    spread: float
    scale: float
    role: str
    equal_steps: tuple[int, ...]


@dataclass(frozen=True)
class DesignTable:
    """The result of :func:`design_table`: one :class:`DesignRow` per term."""

    rows: tuple[DesignRow, ...]
    tol: float

    @property
    def equalities(self) -> list[str]:
        """Names of the equality candidates."""
        return [r.name for r in self.rows if r.role == EQUALITY]

    @property
    def features(self) -> list[str]:
        """Names of the terms kept as cost features."""
        return [r.name for r in self.rows if r.role == COST]

    def split(self, terms: Sequence[Term]) -> tuple[list[Term], list[Term]]:
        """Split ``terms`` (the ones given to :func:`design_table`) into
        ``(features, equality candidates)``."""
        eq = set(self.equalities)
        return [t for t in terms if t.name not in eq], [t for t in terms if t.name in eq]

    def to_dict(self) -> dict:
        """Plain dict (YAML/JSON-ready) the user can edit."""
        rows = []
        for r in self.rows:
            d = asdict(r)
            d["equal_steps"] = list(r.equal_steps)
            rows.append(d)
        return {
            "tol": self.tol,
            "equalities": self.equalities,
            "features": self.features,
            "terms": rows,
        }

    def to_yaml(self) -> str:
        """:meth:`to_dict` as YAML text."""
        import yaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def __str__(self) -> str:
        head = ("term", "type", "dim", "steps", "spread", "max|φ|", "role")
        body = [
            (r.name, r.kind, str(r.dim), str(r.steps), f"{r.spread:.3g}", f"{r.scale:.3g}", r.role)
            for r in self.rows
        ]
        widths = [max(len(row[i]) for row in [head, *body]) for i in range(len(head))]
        lines = [
            "  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in [head, *body]
        ]
        lines.insert(1, "  ".join("-" * w for w in widths))
        lines.append(f"(equality candidate: spread across demos <= {self.tol:g} on every step)")
        return "\n".join(lines)


def design_table(
    terms: Sequence[Term], x: torch.Tensor, y: torch.Tensor, tol: float = 1e-6
) -> DesignTable:
    """Sort candidate terms into equality candidates and cost features.

    Args:
        terms: candidate terms.
        x: ``(D, T+1, n)`` demonstrations.
        y: ``(D, p)`` their scene parameters.
        tol: largest spread across demos that still counts as "equal".

    Returns:
        A :class:`DesignTable` (``print`` it for a text table).

    Raises:
        ShapeError: ``x`` or ``y`` have the wrong shape.
        ConfigError: fewer than two demos, duplicate term names, or a negative tol.
    """
    if x.ndim != 3 or y.ndim != 2 or y.shape[0] != x.shape[0]:
        raise ShapeError(
            f"expected demos x (D, T+1, n) and scenes y (D, p); got {tuple(x.shape)} and "
            f"{tuple(y.shape)}"
        )
    if x.shape[0] < 2:
        raise ConfigError(
            f"design_table compares demonstrations and needs at least 2, got {x.shape[0]}"
        )
    if tol < 0:
        raise ConfigError(f"tol must be ≥ 0, got {tol}")
    names = [t.name for t in terms]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"term names must be unique; repeated: {dup}")
    rows = []
    with torch.no_grad():
        for term in terms:
            term.output_dim(x.shape[2])
            tv = term.evaluate(x, y, jacobian=False)
            v = tv.values  # (D, R, m)
            if v.numel() == 0:
                per_step = v.new_zeros(v.shape[1])
                scale = 0.0
            else:
                per_step = (v.amax(0) - v.amin(0)).amax(-1)  # (R,)
                scale = float(v.abs().max())
            spread = float(per_step.max()) if per_step.numel() else 0.0
            equal = tuple(int(s) for s, ok in zip(tv.steps, per_step <= tol) if ok)
            rows.append(
                DesignRow(
                    name=term.name,
                    kind=type(term).__name__,
                    dim=int(v.shape[2]),
                    steps=int(v.shape[1]),
                    spread=spread,
                    scale=scale,
                    role=EQUALITY if spread <= tol else COST,
                    equal_steps=equal,
                )
            )
    return DesignTable(tuple(rows), float(tol))
