"""Exact relative responses of a base-driven oscillator (the truth for the base-excitation tests)."""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp


def relative_response(t: np.ndarray, base: Callable, f_hz: float, zeta: float) -> np.ndarray:
    """``u = x - b`` of ``u'' + 2 zeta w u' + w^2 u = -b''``, at rest at ``t[0]``, by an ODE solver.

    Solved in absolute coordinates, ``x'' + 2 zeta w x' + w^2 x = 2 zeta w b' + w^2 b``, so
    only the base's velocity enters (a ramp's corner is a step in it, not an impulse).
    ``base`` is a function of time (s) -> mm, vectorised.
    """
    w = 2 * np.pi * f_hz
    h = 1e-6

    def vel(tt):
        return (base(tt + h) - base(tt - h)) / (2 * h)

    def rhs(tt, s):
        bb, vv = base(np.array([tt]))[0], vel(np.array([tt]))[0]
        return [s[1], -w * w * s[0] - 2 * zeta * w * s[1] + 2 * zeta * w * vv + w * w * bb]

    t = np.asarray(t, float)
    s0 = [base(t[:1])[0], vel(t[:1])[0]]
    sol = solve_ivp(rhs, (t[0], t[-1]), s0, t_eval=t, rtol=1e-10, atol=1e-10, max_step=0.002)
    return sol.y[0] - base(t)
