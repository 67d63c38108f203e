"""Collisions and tube exits *between* the output samples of a simulated run.

A run's samples can step over a short excursion into an obstacle or out of the tube. For every
output interval [t_k, t_k+1] this module encloses the state over the whole interval with the
Picard a-priori enclosure of the simulated dynamics (:func:`stt_sym.verify.intervals.picard`):

* sampled-data runs: ẋ = f(x) + g(x) u_k + w(t) with the held input u_k;
* continuous runs: the closed loop [ẋ; ż] = [f + g u(t, x, z) + w; ż(t, z)],

and decides, per interval, "clear" (the enclosure misses every obstacle and, for tube methods,
|e| < 1 on all of it), or "undecided". Undecided intervals are simulated again from their start
state on :data:`SPLIT` sub-intervals (the same plant step, or CVODES, on a finer grid), the new
points are checked exactly and the sub-intervals enclosed again, down to :data:`MAX_DEPTH` levels.
A point that collides or leaves the tube is a violation; an interval still undecided at the end
makes the run "not proven" (never "satisfied"). The argument is in docs/design.md, "Run metrics
between samples".

The enclosure assumes the simulated sample states are the run's states (it bounds the motion
*between* them, not the integrator's own error, which the simulator keeps at rtol 1e-8 or fixed
RK4 steps).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from stt_sym.task.systems import rk4_states
from stt_sym.verify.intervals import IntervalFunction, hull, picard

__all__ = ["InterSample", "check_between_samples"]

#: Sub-intervals per refinement of an undecided interval.
SPLIT = 8
#: Refinement levels: the finest sub-interval is dt / SPLIT**MAX_DEPTH.
MAX_DEPTH = 5
#: At most this many intervals are re-simulated per run (then the rest stay undecided).
MAX_REFINED = 20_000


@dataclass(frozen=True)
class InterSample:
    """Outcome of the between-samples check of one run.

    ``collided`` / ``left_tube``: some point (sample or re-simulated) is inside an obstacle / has
    |e_i| ≥ 1. ``proven`` is True when every interval was shown clear. ``min_clearance`` and
    ``max_abs_e`` are over all points checked, ``points`` their number, ``undecided`` the first
    time window that could not be decided (None when none).
    """

    collided: bool
    left_tube: bool
    proven: bool
    min_clearance: float
    max_abs_e: float | None
    points: int
    refined_intervals: int
    undecided: tuple[float, float] | None


class _Problem:
    """Dynamics, tube error and re-simulation of one run, as Functions built once."""

    def __init__(self, spec, system, disturbance, controller, sampled: bool):
        n = spec.n
        self.spec, self.sampled = spec, sampled
        t = ca.SX.sym("t")
        x = ca.SX.sym("x", n)
        self.tube = getattr(controller, "tube", None)
        nz = self.tube.nz if self.tube is not None else 0
        self.nz = nz
        w = disturbance.expr(t)
        if sampled:
            u = ca.SX.sym("u", n)
            self.rhs = IntervalFunction(ca.Function("held", [t, x, u], [system.xdot(x, u, w)]))
            self._plant = (system, disturbance)  # its step is built only if a refinement needs it
        else:
            tt, xx, zz, uu, *_ = controller.symbols
            xdot = system.xdot(xx, uu, disturbance.expr(tt))
            zdot = self.tube.rhs_expr(tt, zz)
            X = ca.vertcat(xx, zz)
            self.rhs = IntervalFunction(ca.Function("closed", [tt, X], [ca.vertcat(xdot, zdot)]))
            h = ca.SX.sym("h")
            f = ca.Function("closed_rhs", [tt, X], [ca.vertcat(xdot, zdot)])
            X_next = rk4_states(f, tt, X, h, 4)[-1]
            self.closed_step = ca.Function("closed_step", [tt, X, h], [X_next])
        if self.tube is not None:
            tt, xx, zz, _u, e, *_ = controller.symbols
            self.e_box = IntervalFunction(ca.Function("e_box", [tt, xx, zz], [e]))
            self.e_point = ca.Function("e_point", [tt, xx, zz], [e])
        self.obstacles = spec.unsafe

    @cached_property
    def step(self) -> ca.Function:
        """The plant's held-input step (the simulator's), for re-simulating undecided intervals."""
        system, disturbance = self._plant
        return system.step_function(disturbance.expr)

    # --- exact checks at points ---------------------------------------------------------------

    def clearance(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Signed distance of points x (N, n) at times t (N,) to the nearest obstacle."""
        if not self.obstacles:
            return np.full(x.shape[0], np.inf)
        return np.min([u.distance(x, t) for u in self.obstacles], axis=0)

    def abs_e(self, t, x, z) -> np.ndarray:
        zz = z.T if self.nz else np.zeros((0, t.size))
        e = np.asarray(self.e_point.map(t.size)(t[None, :], x.T, zz).full())
        return np.abs(e).max(axis=0)

    # --- enclosures ---------------------------------------------------------------------------

    def enclose(self, a, b, xa, xb, ua, za, zb):
        """(x box, z box, ok) over the intervals [a, b] from the states at their ends."""
        n = self.spec.n
        if self.sampled:
            start = (xa.T, xa.T)
            guess = hull(start, (xb.T, xb.T))
            box, ok = picard(self.rhs, a, b, start, guess, (ua.T, ua.T))
            zbox = hull((za.T, za.T), (zb.T, zb.T))
            return box, zbox, ok
        Xa = np.hstack([xa, za]).T
        Xb = np.hstack([xb, zb]).T
        box, ok = picard(self.rhs, a, b, (Xa, Xa), hull((Xa, Xa), (Xb, Xb)))
        return (box[0][:n], box[1][:n]), (box[0][n:], box[1][n:]), ok

    def clear(self, a, b, xbox, zbox, ok):
        """Intervals proven free of obstacles and (tube methods) with |e| < 1."""
        good = ok.copy()
        for u in self.obstacles:  # the state box of each interval against the obstacle over it
            with np.errstate(invalid="ignore"):
                sep = u.separation(xbox[0].T, xbox[1].T, a, b)
            good &= np.where(np.isnan(sep), -np.inf, sep) > 0
        if self.tube is not None and good.any():
            (elo, ehi), *_ = self.e_box((a, b), xbox, zbox)
            good &= np.all((elo > -1) & (ehi < 1), axis=0)
        return good

    # --- re-simulation ------------------------------------------------------------------------

    def fine_states(self, a, b, xa, ua, za, m: int):
        """States (and z) at m equally spaced times in (a, b] for every interval, shape (M, m, ·).

        One RK4 step of (b - a)/m (4 substeps) per sub-interval from the interval's start state,
        for all intervals at once: a finer simulation of the same run.
        """
        h = (b - a) / m
        M = a.size
        if self.sampled:
            fn = self.step.map(M)
            xs, zs = [], []
            x = xa.T
            for j in range(m):
                x = np.asarray(fn((a + j * h)[None, :], x, ua.T, h[None, :]).full())
                xs.append(x.T)
                zs.append(za)
            return np.stack(xs, axis=1), np.stack(zs, axis=1)
        fn = self.closed_step.map(M)
        X = np.hstack([xa, za]).T
        out = []
        for j in range(m):
            X = np.asarray(fn((a + j * h)[None, :], X, h[None, :]).full())
            out.append(X.T)
        out = np.stack(out, axis=1)
        n = self.spec.n
        return out[:, :, :n], out[:, :, n:]


def check_between_samples(spec, system, disturbance, controller, traj, *, sampled: bool) -> InterSample:
    """Check collisions and |e| < 1 over the whole run, not only at its samples.

    Parameters
    ----------
    traj : Trajectory
        The simulated run (t, x, u and, for STT controllers, z).
    sampled : bool
        True for the held-input (ZOH) loop, False for the continuous closed loop.
    """
    t, x, u = traj.t, traj.x, traj.u
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return InterSample(True, True, False, -np.inf, np.inf, t.size, 0, (float(t[0]), float(t[-1])))
    prob = _Problem(spec, system, disturbance, controller, sampled)
    nz = prob.nz
    z = traj.z if traj.z is not None and nz else np.zeros((t.size, 0))
    clear_pts = prob.clearance(x, t)
    min_clear = float(clear_pts.min())
    collided = bool(min_clear <= 0)
    max_e = None
    left = False
    if prob.tube is not None:
        ae = prob.abs_e(t, x, z)
        max_e = float(ae.max())
        left = bool(max_e >= 1)
    points = t.size
    a, b = t[:-1], t[1:]
    xa, xb, ua = x[:-1], x[1:], u[:-1]
    za, zb = z[:-1], z[1:]
    depth = 0
    refined = 0
    undecided = None
    while a.size:
        xbox, zbox, ok = prob.enclose(a, b, xa, xb, ua, za, zb)
        bad = np.flatnonzero(~prob.clear(a, b, xbox, zbox, ok))
        if bad.size == 0:
            break
        if depth >= MAX_DEPTH or refined + bad.size > MAX_REFINED:
            undecided = (float(a[bad].min()), float(b[bad].max()))
            break
        refined += bad.size
        a, b, xa, ua, za = a[bad], b[bad], xa[bad], ua[bad], za[bad]
        xs, zs = prob.fine_states(a, b, xa, ua, za, SPLIT)  # (M, SPLIT, ·)
        frac = np.arange(1, SPLIT + 1) / SPLIT
        ts = a[:, None] + (b - a)[:, None] * frac[None, :]
        ts[:, -1] = b
        flat_x = xs.reshape(a.size * SPLIT, xs.shape[-1])
        flat_z = zs.reshape(a.size * SPLIT, zs.shape[-1])
        cl = prob.clearance(flat_x, ts.ravel())
        if not np.all(np.isfinite(flat_x)):
            collided = left = True
            break
        min_clear = min(min_clear, float(cl.min()))
        collided |= bool(cl.min() <= 0)
        if prob.tube is not None:
            ae = prob.abs_e(ts.ravel(), flat_x, flat_z)
            max_e = max(max_e, float(ae.max()))
            left |= bool(ae.max() >= 1)
        points += flat_x.shape[0]
        if collided or left:  # a violation is established; no need to decide the rest
            break
        starts = np.concatenate([a[:, None], ts[:, :-1]], axis=1)
        x_starts = np.concatenate([xa[:, None, :], xs[:, :-1]], axis=1)
        z_starts = np.concatenate([za[:, None, :], zs[:, :-1]], axis=1)
        a, b = starts.ravel(), ts.ravel()
        xa, xb = x_starts.reshape(flat_x.shape), flat_x
        ua = np.repeat(ua, SPLIT, axis=0)
        za, zb = z_starts.reshape(flat_z.shape), flat_z
        depth += 1
    proven = undecided is None and not collided and not left
    return InterSample(collided, left, proven, min_clear, max_e, points, refined, undecided)
