"""Reference signals: the degree-9 transition of Seifried & Blajer (Sec. 5) and the new reference (18)-(19).

The transition rises from ``y0`` to ``yf`` over ``[t0, tf]`` and is held at ``y0`` before and ``yf``
after (the raw polynomial diverges outside). It is C^4 at both ends.

The new reference ybar_ref of eq. (18) is the only bounded solution of
``d/dt ybar = lam ybar + lam p2 y_ref`` (initial value (19)),
``ybar_ref(t) = -lam p2 int_t^inf e^{-lam (s - t)} y_ref(s) ds``. Integrating (18) forward is unstable
(errors grow like e^{lam t}); it is evaluated here in closed form by repeated integration by parts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from math import factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["TransitionReference", "NewReference", "PAPER_REFERENCE"]

# p(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9, coefficients by ascending power.
_COEFFS = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)


def _poly_derivative_coeffs(order: int) -> NDArray:
    c = _COEFFS.copy()
    for _ in range(order):
        c = c[1:] * np.arange(1, len(c))
    return c


_DERIV_COEFFS = [_poly_derivative_coeffs(k) for k in range(10)]


@dataclass(frozen=True)
class TransitionReference:
    """y_ref(t) = y0 + p(tau) (yf - y0), tau = (t - t0)/(tf - t0), held outside [t0, tf].

    Parameters
    ----------
    y0, yf : float
        Start and end value in rad. Paper: 0 and pi/4.
    t0, tf : float
        Start and end of the transition in s, t0 >= 0 and tf > t0. Paper: 0 and 3.
    """

    y0: float = 0.0
    yf: float = math.pi / 4.0
    t0: float = 0.0
    tf: float = 3.0

    def __post_init__(self) -> None:
        for name in ("y0", "yf", "t0", "tf"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"TransitionReference.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.t0 < 0.0:
            raise ValueError(f"TransitionReference.t0 must be >= 0, got {self.t0!r}")
        if not self.tf > self.t0:
            raise ValueError(f"TransitionReference.tf must be > t0 = {self.t0}, got {self.tf!r}")

    def derivatives(self, t: ArrayLike, order: int = 3) -> NDArray:
        """y_ref and its time derivatives up to ``order`` (<= 9): array of shape ``(order + 1,) + t.shape``."""
        if not 0 <= order <= 9:
            raise ValueError(f"order must lie in [0, 9], got {order!r}")
        t = np.asarray(t, dtype=float)
        T = self.tf - self.t0
        tau = np.clip((t - self.t0) / T, 0.0, 1.0)
        inside = (t > self.t0) & (t < self.tf)
        out = np.empty((order + 1,) + t.shape)
        dy = self.yf - self.y0
        for k in range(order + 1):
            val = np.polynomial.polynomial.polyval(tau, _DERIV_COEFFS[k]) * dy / T**k
            if k == 0:
                out[0] = self.y0 + val
            else:
                out[k] = np.where(inside, val, 0.0)
        return out

    def __call__(self, t: ArrayLike) -> NDArray:
        """y_ref(t)."""
        return self.derivatives(t, 0)[0]

    def scalar(self, t: float) -> tuple[float, float, float]:
        """(y_ref, y_ref_dot, y_ref_ddot) at a float ``t``, in plain Python (the scalar env's fast path)."""
        if t <= self.t0:
            return self.y0, 0.0, 0.0
        if t >= self.tf:
            return self.yf, 0.0, 0.0
        T = self.tf - self.t0
        s = (t - self.t0) / T
        dy = self.yf - self.y0
        s2 = s * s
        s3 = s2 * s
        p0 = s3 * s2 * (126.0 + s * (-420.0 + s * (540.0 + s * (-315.0 + 70.0 * s))))
        p1 = s2 * s2 * (630.0 + s * (-2520.0 + s * (3780.0 + s * (-2520.0 + 630.0 * s))))
        p2 = s3 * (2520.0 + s * (-12600.0 + s * (22680.0 + s * (-17640.0 + 5040.0 * s))))
        return self.y0 + p0 * dy, p1 * dy / T, p2 * dy / (T * T)

    def with_target(self, yf: float) -> TransitionReference:
        """The same transition to another end value."""
        return TransitionReference(self.y0, yf, self.t0, self.tf)


PAPER_REFERENCE = TransitionReference()
"""Sec. 5: y0 = 0, yf = pi/4, t0 = 0, tf = 3 s."""


@dataclass(frozen=True)
class NewReference:
    """The bounded new reference ybar_ref of eqs. (18)-(19), in closed form.

    Parameters
    ----------
    reference : TransitionReference
        The original reference y_ref.
    lam : float
        The unstable eigenvalue lambda_2 > 0 of the linearised internal dynamics (12).
    p2 : float
        The input weight p_2 of the unstable mode, eq. (13).

    Notes
    -----
    The terms of the sum cancel: the absolute error is about ``1e-16 |p2 (yf - y0)| max_k S_k / L**k``,
    ``L = lam (tf - t0)``, ``S_k`` the sum of the absolute coefficients of ``p^(k)(tau)``: about 4e-13 for
    the paper (L = 15.8), 2e-11 at L = 2 and 1e-6 at L = 0.5.
    """

    reference: TransitionReference
    lam: float
    p2: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lam) and self.lam > 0.0):
            raise ValueError(f"NewReference.lam must be finite and > 0 (an unstable mode), got {self.lam!r}")
        if not math.isfinite(self.p2):
            raise ValueError(f"NewReference.p2 must be finite, got {self.p2!r}")
        object.__setattr__(self, "lam", float(self.lam))  # plain floats keep the scalar path fast
        object.__setattr__(self, "p2", float(self.p2))

    @cached_property
    def _series(self) -> tuple[float, ...]:
        """Coefficients (ascending in tau) of S(tau) = sum_k p^(k)(tau) / (T^k lam^(k+1)), and S(1) last."""
        T = self.reference.tf - self.reference.t0
        c = np.zeros(10)
        for k in range(10):
            dk = _DERIV_COEFFS[k] / (T**k * self.lam ** (k + 1))
            c[: len(dk)] += dk
        return (*(float(v) for v in c), float(np.sum(c)))

    @cached_property
    def _unit(self) -> TransitionReference:
        r = self.reference
        return TransitionReference(0.0, 1.0, r.t0, r.tf)

    def _unit_integral(self, t: NDArray) -> NDArray:
        """U(t) = int_t^inf e^{-lam (s - t)} P(s) ds of the unit transition P (0 -> 1, this timing).

        With a = max(t, t0): int_a^tf e^{-lam (s - a)} p(s) ds = S(tau_a) - e^{-lam (tf - a)} S(1) (repeated
        integration by parts), weighted by e^{-lam (a - t)}, plus the held tail e^{-lam (tf - t)} / lam;
        U = 1/lam for t >= tf.
        """
        r, lam, c = self.reference, self.lam, self._series
        a = np.maximum(t, r.t0)
        s = np.clip((a - r.t0) / (r.tf - r.t0), 0.0, 1.0)
        poly = np.full_like(s, c[9])
        for j in range(8, -1, -1):
            poly = poly * s + c[j]
        to_end = np.maximum(r.tf - a, 0.0)
        inner = np.exp(-lam * (a - t)) * (poly - np.exp(-lam * to_end) * c[10]) + np.exp(-lam * (to_end + a - t)) / lam
        return np.where(t < r.tf, inner, 1.0 / lam)

    def derivatives(
        self, t: ArrayLike, y0: ArrayLike | None = None, yf: ArrayLike | None = None
    ) -> tuple[NDArray, NDArray, NDArray]:
        """(ybar_ref, ybar_ref_dot, ybar_ref_ddot) at ``t``.

        ``y0``, ``yf`` (broadcast against ``t``; default: the reference's own) give the new reference of
        another transition with the same timing: ybar_ref is affine in them, ybar_ref = -lam p2 (y0/lam +
        (yf - y0) U(t)), so one evaluation serves a batch of episodes with different targets.
        ybar' = lam (ybar + p2 y_ref), ybar'' = lam ybar' + lam p2 y_ref_dot, from (18).
        """
        t = np.asarray(t, dtype=float)
        y0 = np.asarray(self.reference.y0 if y0 is None else y0, dtype=float)
        dy = np.asarray(self.reference.yf if yf is None else yf, dtype=float) - y0
        lam, p2 = self.lam, self.p2
        p = self._unit.derivatives(t, 1)
        yb = -lam * p2 * (y0 / lam + dy * self._unit_integral(t))
        yb1 = lam * (yb + p2 * (y0 + dy * p[0]))
        return yb, yb1, lam * yb1 + lam * p2 * dy * p[1]

    def scalar(self, t: float, y0: float | None = None, yf: float | None = None) -> tuple[float, float, float]:
        """:meth:`derivatives` at a float ``t`` in plain Python (the fast path of a single closed loop)."""
        r, lam, p2 = self.reference, self.lam, self.p2
        y0 = r.y0 if y0 is None else y0
        dy = (r.yf if yf is None else yf) - y0
        if t < r.tf:
            c = self._series
            a = t if t > r.t0 else r.t0
            s = (a - r.t0) / (r.tf - r.t0)
            poly = c[9]
            for j in range(8, -1, -1):
                poly = poly * s + c[j]
            inner = math.exp(-lam * (a - t)) * (poly - math.exp(-lam * (r.tf - a)) * c[10])
            unit = inner + math.exp(-lam * (r.tf - t)) / lam
        else:
            unit = 1.0 / lam
        p0, p1, _ = self._unit.scalar(t)
        yb = -lam * p2 * (y0 / lam + dy * unit)
        yb1 = lam * (yb + p2 * (y0 + dy * p0))  # (18)
        return yb, yb1, lam * yb1 + lam * p2 * dy * p1

    def __call__(self, t: ArrayLike) -> NDArray:
        """ybar_ref(t)."""
        return self.derivatives(t)[0]


def _check_factorial() -> None:  # pragma: no cover - import-time sanity of the coefficient table
    assert _DERIV_COEFFS[9][0] == 70 * factorial(9)


_check_factorial()
