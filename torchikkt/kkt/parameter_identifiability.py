"""Which constraint parameters the demos determine: the SVD of the joint fit's reduced
Jacobian in relative units (``∂r/∂ log θ``), its null directions, and for rational null
directions an integer basis of the monomials ``∏ θ_i^{e_i}`` the demos do determine
(:func:`~torchikkt.kkt.fit_joint` reports it; :mod:`torchikkt.kkt.joint` derives it)."""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

__all__ = ["ParameterIdentifiability", "parameter_identifiability"]


@dataclass
class ParameterIdentifiability:
    """Which constraint parameters the demos determine (SVD of the reduced Jacobian).

    Attributes:
        names: one name per scalar parameter.
        singular_values: ``(p,)`` of ``∂r/∂ log θ`` (columns of zero parameters: ``∂r/∂θ``),
            descending, divided by the largest.
        null_directions: ``(p, k)`` orthonormal directions (in those units) along which the
            reduced residual does not change to first order.
        rtol: the relative singular-value cutoff used.
    """

    names: list[str]
    singular_values: np.ndarray
    null_directions: np.ndarray
    rtol: float

    @property
    def nullity(self) -> int:
        return int(self.null_directions.shape[1])

    @property
    def identifiable(self) -> bool:
        """Whether the demos determine every parameter."""
        return self.nullity == 0

    def determines(self, exponents) -> bool:
        """Whether the monomial ``∏ θ_i^{e_i}`` is determined (``e`` ⟂ every null direction).

        Args:
            exponents: ``(p,)`` exponents ``e`` (a linear combination of ``log θ``).
        """
        e = np.asarray(exponents, dtype=float)
        if not self.nullity:
            return True
        scale = max(float(np.abs(e).max()), 1e-300)
        return bool(np.abs(self.null_directions.T @ e).max() <= 1e3 * self.rtol * scale + 1e-9)

    def rational_null_directions(self, max_denominator: int = 12) -> list[list[Fraction]] | None:
        """The null directions as rational vectors (largest entry 1), or ``None`` if they
        are not (within 1e-6) rational with small denominators."""
        out = []
        for v in _echelon_basis(self.null_directions):
            approx = [Fraction(float(c)).limit_denominator(max_denominator) for c in v]
            if np.abs(np.array([float(a) for a in approx]) - v).max() > 1e-6:
                return None
            out.append(approx)
        return out

    def monomial_basis(self, max_denominator: int = 12) -> list[list[int]] | None:
        """An integer basis of the exponent vectors ``e`` with ``∏ θ_i^{e_i}`` determined.

        ``None`` when the null directions are not rational (then only :meth:`determines`
        answers). With no null direction every parameter is determined: the unit vectors.
        """
        rational = self.rational_null_directions(max_denominator)
        if rational is None:
            return None
        return _integer_complement(rational, len(self.names))

    def describe(self) -> str:
        """Text: the free combinations and the determined monomials."""
        if self.identifiable:
            return "the demos determine every constraint parameter"
        lines = [f"{self.nullity} parameter combination(s) are not determined by the demos:"]
        rational = self.rational_null_directions()
        if rational is not None:
            for v in rational:
                lines.append("  free: scaling " + _scaling_text(v, self.names))
            basis = _integer_complement(rational, len(self.names))
            determined = ", ".join(_monomial_text(e, self.names) for e in basis)
            lines.append(f"  determined: {determined} (and their products)")
        else:
            for v in self.null_directions.T:
                terms = " ".join(
                    f"{c:+.3g}·Δlog {n}" for c, n in zip(v, self.names) if abs(c) > 1e-9
                )
                lines.append(f"  free: {terms}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        basis = self.monomial_basis()
        return {
            "names": list(self.names),
            "identifiable": self.identifiable,
            "nullity": self.nullity,
            "singular_values": self.singular_values.tolist(),
            "null_directions": self.null_directions.T.tolist(),
            "determined_monomials": None
            if basis is None
            else [_monomial_text(e, self.names) for e in basis],
        }


def _echelon_basis(null: np.ndarray) -> list[np.ndarray]:
    """The columns of ``null`` turned into a reduced-echelon basis of the same span (each
    scaled so its pivot entry is 1), which is rational when the span is."""
    if null.shape[1] == 0:
        return []
    a = null.T.copy()  # (k, p)
    rows, col = [], 0
    k, p = a.shape
    r = 0
    while r < k and col < p:
        piv = r + int(np.argmax(np.abs(a[r:, col])))
        if abs(a[piv, col]) < 1e-9:
            col += 1
            continue
        a[[r, piv]] = a[[piv, r]]
        a[r] = a[r] / a[r, col]
        for i in range(k):
            if i != r:
                a[i] = a[i] - a[i, col] * a[r]
        rows.append(a[r].copy())
        r += 1
        col += 1
    out = []
    for v in rows:
        top = v[np.argmax(np.abs(v))]
        out.append(v / top)
    return out


def _integer_complement(rational: list[list[Fraction]], p: int) -> list[list[int]]:
    """An integer basis of ``{e : e · v = 0 for every v}`` (exact, over the rationals)."""
    rows = [list(v) for v in rational]
    # reduced row echelon form over Fractions
    pivots: list[int] = []
    r = 0
    for c in range(p):
        piv = next((i for i in range(r, len(rows)) if rows[i][c] != 0), None)
        if piv is None:
            continue
        rows[r], rows[piv] = rows[piv], rows[r]
        lead = rows[r][c]
        rows[r] = [v / lead for v in rows[r]]
        for i in range(len(rows)):
            if i != r and rows[i][c] != 0:
                f = rows[i][c]
                rows[i] = [a - f * b for a, b in zip(rows[i], rows[r])]
        pivots.append(c)
        r += 1
        if r == len(rows):
            break
    basis = []
    for fcol in (c for c in range(p) if c not in pivots):
        vec = [Fraction(0)] * p
        vec[fcol] = Fraction(1)
        for i, pc in enumerate(pivots):
            vec[pc] = -rows[i][fcol]
        den = 1
        for v in vec:
            den = den * v.denominator // _gcd(den, v.denominator)
        ints = [int(v * den) for v in vec]
        g = 0
        for k in ints:
            g = _gcd(g, abs(k))
        ints = [k // g for k in ints] if g > 1 else ints
        if next(k for k in ints if k != 0) < 0:
            ints = [-k for k in ints]
        basis.append(ints)
    return basis


def _gcd(a: int, b: int) -> int:
    while b:
        a, b = b, a % b
    return abs(a)


def _monomial_text(e, names) -> str:
    parts = []
    for c, n in zip(e, names):
        if c == 0:
            continue
        parts.append(n if c == 1 else f"{n}^{c}")
    return "·".join(parts) if parts else "1"


def _scaling_text(v, names) -> str:
    den = 1
    for c in v:
        den = den * c.denominator // _gcd(den, c.denominator)
    ints = [int(c * den) for c in v]
    if next(k for k in ints if k) < 0:
        ints = [-k for k in ints]  # the first parameter named grows with s
    parts = []
    for k, n in zip(ints, names):
        if k:
            parts.append(f"{n} ∝ s^{k}" if k != 1 else f"{n} ∝ s")
    return ", ".join(parts)


def parameter_identifiability(
    jacobian: np.ndarray, theta: np.ndarray, names: list[str], rtol: float = 1e-8
) -> ParameterIdentifiability:
    """SVD of the reduced Jacobian in relative units (``∂r/∂ log θ`` where ``θ ≠ 0``).

    Args:
        jacobian: ``(rows, p)`` reduced residual Jacobian.
        theta: ``(p,)`` parameters.
        names: a name per parameter.
        rtol: singular values at most ``rtol`` times the largest count as zero.
    """
    scale = np.where(np.abs(theta) > 0, np.abs(theta), 1.0)
    scaled = jacobian * scale[None, :]
    p = scaled.shape[1]
    _, s, vt = np.linalg.svd(scaled, full_matrices=True)
    sv = np.zeros(p)
    sv[: s.size] = s
    top = float(sv.max()) if p else 0.0
    null = vt[sv <= rtol * top].T if top > 0 else np.eye(p)
    # signs: a direction's entries relative to log θ (theta's sign folded in)
    null = null * np.sign(np.where(theta != 0, theta, 1.0))[:, None]
    return ParameterIdentifiability(
        names=list(names),
        singular_values=sv / top if top > 0 else sv,
        null_directions=null,
        rtol=rtol,
    )
