"""Forward-mode differentiation over numpy arrays: a value and its exact derivative, carried together.

The laser solve's residuals are short chains of dot and cross products, normalisations and the
lens projection; carrying ``d(value)/d(inputs)`` through them gives their exact Jacobian at numpy
speed (for the lens, mrcal's own gradients). A :class:`Fwd` holds ``v`` (..., k) and ``d``
(..., k, p), the derivative of every component with respect to ``p`` inputs (None: a constant);
leading dimensions broadcast as numpy's do. Scalars are kept as k = 1.
"""

from __future__ import annotations

import mrcal
import numpy as np


def _add(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
    if a is None:
        return b
    if b is None:
        return a
    return a + b


class Fwd:
    """A value ``v`` (..., k) and its derivative ``d`` (..., k, p) with respect to p inputs (or None)."""

    __slots__ = ("v", "d")
    __array_ufunc__ = None  # ``array + Fwd`` and the like go to Fwd's reflected operators

    def __init__(self, v: np.ndarray, d: np.ndarray | None = None) -> None:
        self.v = np.asarray(v, float)
        self.d = d

    @classmethod
    def inputs(cls, v: np.ndarray) -> "Fwd":
        """The inputs themselves (p,): derivative the identity."""
        v = np.asarray(v, float)
        return cls(v, np.eye(v.size))

    def __getitem__(self, i: slice | int) -> "Fwd":
        """Components ``i`` of the last axis (an int keeps a length-1 axis)."""
        s = slice(i, i + 1) if isinstance(i, int) else i
        return Fwd(self.v[..., s], None if self.d is None else self.d[..., s, :])

    def __add__(self, o: "Fwd | np.ndarray | float") -> "Fwd":
        o = lift(o)
        return Fwd(self.v + o.v, _add(self.d, o.d))

    __radd__ = __add__

    def __sub__(self, o: "Fwd | np.ndarray | float") -> "Fwd":
        o = lift(o)
        return Fwd(self.v - o.v, _add(self.d, None if o.d is None else -o.d))

    def __rsub__(self, o: "Fwd | np.ndarray | float") -> "Fwd":
        return lift(o) - self

    def __neg__(self) -> "Fwd":
        return Fwd(-self.v, None if self.d is None else -self.d)

    def __mul__(self, o: "Fwd | np.ndarray | float") -> "Fwd":
        o = lift(o)
        d = _add(None if o.d is None else self.v[..., None] * o.d, None if self.d is None else o.v[..., None] * self.d)
        return Fwd(self.v * o.v, d)

    __rmul__ = __mul__

    def __truediv__(self, o: "Fwd | np.ndarray | float") -> "Fwd":
        o = lift(o)
        q = self.v / o.v
        d = _add(None if self.d is None else self.d / o.v[..., None], None if o.d is None else -(q / o.v)[..., None] * o.d)
        return Fwd(q, d)


def lift(x: "Fwd | np.ndarray | float") -> Fwd:
    return x if isinstance(x, Fwd) else Fwd(np.asarray(x, float))


def dot(a: Fwd | np.ndarray, b: Fwd | np.ndarray) -> Fwd:
    """Dot product over the last axis, kept as length 1."""
    a, b = lift(a), lift(b)
    v = np.sum(a.v * b.v, axis=-1, keepdims=True)
    d = _add(None if b.d is None else np.sum(a.v[..., None] * b.d, axis=-2, keepdims=True),
             None if a.d is None else np.sum(b.v[..., None] * a.d, axis=-2, keepdims=True))
    return Fwd(v, d)


def cross(a: Fwd | np.ndarray, b: Fwd | np.ndarray) -> Fwd:
    a, b = lift(a), lift(b)
    v = np.cross(a.v, b.v)
    d = _add(None if a.d is None else np.cross(a.d, b.v[..., None], axisa=-2, axisb=-2, axisc=-2),
             None if b.d is None else np.cross(a.v[..., None], b.d, axisa=-2, axisb=-2, axisc=-2))
    return Fwd(v, d)


def _unary(a: Fwd, v: np.ndarray, dv: np.ndarray) -> Fwd:
    return Fwd(v, None if a.d is None else dv[..., None] * a.d)


def sqrt(a: Fwd) -> Fwd:
    v = np.sqrt(a.v)
    return _unary(a, v, 0.5 / v)


def sin(a: Fwd) -> Fwd:
    return _unary(a, np.sin(a.v), np.cos(a.v))


def cos(a: Fwd) -> Fwd:
    return _unary(a, np.cos(a.v), -np.sin(a.v))


def exp(a: Fwd) -> Fwd:
    v = np.exp(a.v)
    return _unary(a, v, v)


def norm(a: Fwd) -> Fwd:
    return sqrt(dot(a, a))


def normalized(a: Fwd) -> Fwd:
    return a / norm(a)


def concat(parts: list[Fwd]) -> Fwd:
    """Join along the last axis (broadcasting the leading ones)."""
    shape = np.broadcast_shapes(*[p.v.shape[:-1] for p in parts])
    v = np.concatenate([np.broadcast_to(p.v, shape + p.v.shape[-1:]) for p in parts], axis=-1)
    if all(p.d is None for p in parts):
        return Fwd(v)
    n = next(p.d.shape[-1] for p in parts if p.d is not None)
    d = np.concatenate([np.zeros(shape + (p.v.shape[-1], n)) if p.d is None
                        else np.broadcast_to(p.d, shape + p.d.shape[-2:]) for p in parts], axis=-2)
    return Fwd(v, d)


def where(mask: np.ndarray, a: Fwd, fill: float) -> Fwd:
    """``a`` where ``mask`` (...,) holds, else the constant ``fill`` (derivative 0)."""
    m = mask[..., None]
    return Fwd(np.where(m, a.v, fill), None if a.d is None else np.where(m[..., None], a.d, 0.0))


def project(X: Fwd, lensmodel: str, intrinsics: np.ndarray) -> Fwd:
    """Pixels (..., 2) of camera-frame points (..., 3) through mrcal's lens model, with the chain rule
    through mrcal's exact gradient of the projection."""
    if X.d is None:
        return Fwd(mrcal.project(np.ascontiguousarray(X.v), lensmodel, intrinsics))
    q, dq_dX, _ = mrcal.project(np.ascontiguousarray(X.v), lensmodel, intrinsics, get_gradients=True)
    return Fwd(q, np.einsum("...ij,...jp->...ip", dq_dX, X.d))
