"""Collisions and tube exits *between* the output samples of a simulated run.

A run's samples can step over a short excursion into an obstacle or out of the tube. For every
output interval [t_k, t_k+1] this module encloses the state over the whole interval with the
Picard a-priori enclosure of the simulated dynamics (:func:`stt_sym.verify.intervals.picard`):

* sampled-data runs: ẋ = f(x) + g(x) u_k + w(t) with the held input u_k;
* continuous runs: the closed loop [ẋ; ż] = [f + g u(t, x, z) + w; ż(t, z)],

and decides, per interval, two things apart: whether the enclosure misses every obstacle (the
task) and, for tube methods, whether |e| < 1 on all of it (the tube, the STT's own guarantee).
Intervals undecided on either are simulated again from their start state on :data:`SPLIT`
sub-intervals (fixed RK4 steps of the same plant or closed loop, on a finer grid), the new points
are checked exactly and the sub-intervals enclosed again, down to :data:`MAX_DEPTH` levels. A
re-simulation must reproduce the run (end at its samples, :data:`RESIM_TOL`); one that does not
(a fixed step too long for a stiff loop) is stepped again with shorter steps, and where it still
does not, its intervals stay undecided: points that are not the run's decide nothing. A point inside an
obstacle is a collision (the task is violated, nothing more needs deciding); a point with
|e| ≥ 1 shows the run left its tube (then only the obstacles still need deciding). An interval
still undecided on the obstacles at the end makes the run "not proven" (never "satisfied"). The
argument is in docs/design.md, "Run metrics between samples".

The disturbance enters the enclosure as its own expression w(t, x) when interval arithmetic
encloses it (the smooth and constant kinds), and otherwise as the whole box [−w̄, w̄]ⁿ, which every
kind satisfies (piecewise-constant and state-feedback kinds): sound either way.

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
from stt_sym.verify.pieces import PieceIntervals, PieceValues, by_pieces, piece_of

__all__ = ["InterSample", "check_between_samples"]

#: Sub-intervals per refinement of an undecided interval and refinement levels (the finest
#: sub-interval is dt / SPLIT**MAX_DEPTH = dt/32 768 either way), for the continuous closed loop
#: and for a held-input run. The continuous loop's intervals are halved: most are decided one
#: level down, and each re-simulation is of the whole closed loop. A held-input run keeps 8: its
#: re-simulation is a plant step only, and the finer points keep its smallest clearance (a
#: minimum over the points checked) as close to the true one as before.
SPLIT, MAX_DEPTH = 2, 15
SPLIT_HELD, MAX_DEPTH_HELD = 8, 5
#: At most this many intervals are re-simulated per run, or REFINED_PER_INTERVAL per output
#: interval where that is more (then the rest stay undecided): enough to halve every interval of
#: a run four times (a stiff closed loop whose Picard enclosure needs 1/16 of the output step).
MAX_REFINED = 40_000
REFINED_PER_INTERVAL = 16
#: The re-simulation of an output interval of a continuous run must end at the run's own sample
#: there to RESIM_TOL, relative to 1 + |x| (far above the simulator's error, rtol 1e-8, far below
#: a divergence; a held-input run, whose fixed steps are the simulator's own and which a
#: discontinuous w makes differ from finer ones by more, is held to DIVERGED_TOL);
#: otherwise it is stepped again with 4× as many steps, up to MAX_STEPS_PER_SUB RK4 steps per
#: sub-interval, and left undecided if it still misses. A deeper level keeps the steps of the
#: interval it refines (so its steps are shorter) and is held to DIVERGED_TOL against the coarser
#: re-simulation's states, whose own error is of order RESIM_TOL: it catches a divergence.
RESIM_TOL = 1e-5
DIVERGED_TOL = 1e-3
MAX_STEPS_PER_SUB = 256


@dataclass(frozen=True)
class InterSample:
    """Outcome of the between-samples check of one run.

    ``collided`` / ``left_tube``: some point (sample or re-simulated) is inside an obstacle / has
    |e_i| ≥ 1. ``proven`` is True when every interval was shown free of obstacles (the task
    between samples); ``tube_proven`` when every interval was shown to keep |e| < 1 (None for a
    method without a tube; False when it left, or could not be decided). ``min_clearance`` and
    ``max_abs_e`` are over all points checked, ``points`` their number, ``undecided`` the first
    time window whose obstacles could not be decided (None when none).
    """

    collided: bool
    left_tube: bool
    proven: bool
    tube_proven: bool | None
    min_clearance: float
    max_abs_e: float | None
    points: int
    refined_intervals: int
    undecided: tuple[float, float] | None
    why: str = ""  # why the undecided window stayed undecided

    def note(self) -> str | None:
        """The run's note on an undecided window (None when every interval was decided)."""
        if self.undecided is None:
            return None
        a, b = self.undecided
        return f"between samples: undecided on t ∈ [{a:.6g}, {b:.6g}] s ({self.why or 'not decided'})"


class _TimeBox:
    """A :class:`~stt_sym.verify.pieces.PieceIntervals` called as an IntervalFunction of
    (t box, *boxes): the time box gives the cells, an empty box (no tube state) is dropped."""

    def __init__(self, pieces: PieceIntervals):
        self.pieces = pieces

    def __call__(self, t_box, *boxes):
        return self.pieces(t_box[0], t_box[1], *(b for b in boxes if np.shape(b[0])[0]))


class _Problem:
    """Dynamics, tube error and re-simulation of one run, as Functions built once."""

    def __init__(self, spec, system, disturbance, controller, sampled: bool):
        n = spec.n
        self.spec, self.sampled, self.disturbance = spec, sampled, disturbance
        t = ca.SX.sym("t")
        x = ca.SX.sym("x", n)
        self.tube = getattr(controller, "tube", None)
        nz = self.tube.nz if self.tube is not None else 0
        self.nz = nz
        # w in the enclosure: its own expression, or an interval input boxed by [-w̄, w̄]^n.
        self.exact_w = disturbance.exact_enclosure
        self.w_bound = float(disturbance.bound)
        ws = ca.SX.sym("w", n)
        w_in = [] if self.exact_w else [ws]
        # A spline tube: each interval by its own segment (verify.pieces), the whole expression
        # only for the re-simulation of the few intervals a knot cuts.
        self.by_pieces = self.tube is not None and by_pieces(self.tube)
        if sampled:
            u = ca.SX.sym("u", n)
            w = disturbance.expr(t, x) if self.exact_w else ws
            self.rhs = IntervalFunction(ca.Function("held", [t, x, u, *w_in], [system.xdot(x, u, w)]))
            self._plant = (system, disturbance)  # its step is built only if a refinement needs it
        else:
            tt, xx, zz, uu, *_ = controller.symbols
            xdot = system.xdot(xx, uu, disturbance.expr(tt, xx))
            zdot = self.tube.rhs_expr(tt, zz)
            X = ca.vertcat(xx, zz)
            if not self.by_pieces:
                xdot_box = xdot if self.exact_w else system.xdot(xx, uu, ws)
                self.rhs = IntervalFunction(
                    ca.Function("closed", [tt, X, *w_in], [ca.vertcat(xdot_box, zdot)])
                )
            h = ca.SX.sym("h")
            f = ca.Function("closed_rhs", [tt, X], [ca.vertcat(xdot, zdot)])
            X_next = rk4_states(f, tt, X, h, 4)[-1]
            self.closed_step = ca.Function("closed_step", [tt, X, h], [X_next])
        if self.by_pieces:
            self._piecewise(system, disturbance, controller, ws)
        elif self.tube is not None:
            tt, xx, zz, _u, e, *_ = controller.symbols
            self.e_box = IntervalFunction(ca.Function("e_box", [tt, xx, zz], [e]))
            self.e_point = ca.Function("e_point", [tt, xx, zz], [e])
        self.obstacles = spec.unsafe

    def _piecewise(self, system, disturbance, controller, ws):
        """The same Functions of a tube without ODE state built on its pieces' forms
        (:mod:`stt_sym.verify.pieces`): the law is applied to the form of the piece each time lies
        in, not to the whole chain of pieces."""
        n = self.spec.n
        x, h = ca.SX.sym("x", n), ca.SX.sym("h")
        none = ca.SX(0, 1)

        def law(t, lo, up, xx):
            return controller.law_on(t, xx, none, lo, up, none)

        def error(t, lo, up, xx):
            return [law(t, lo, up, xx)[1]]

        self.e_box = _TimeBox(PieceIntervals(self.tube, error, "e_box", [x]))
        self.e_point = PieceValues(self.tube, error, "e_point", [x])
        if self.sampled:
            return

        def rhs(t, lo, up, xx, *w):
            return [system.xdot(xx, law(t, lo, up, xx)[0], w[0] if w else disturbance.expr(t, xx))]

        w_in = [] if self.exact_w else [ws]
        self.rhs = _TimeBox(PieceIntervals(self.tube, rhs, "closed", [x, *w_in]))

        def step(t, lo, up, xx, hh):
            # RK4 of the closed loop on this piece: its right-hand side at (t, x), evaluated at
            # the stage times and states by substitution (a held piece's form has no t in it).
            (r,) = rhs(t, lo, up, xx)
            at = ca.vertcat(t, xx)
            return [rk4_states(lambda tk, xk: ca.substitute(r, at, ca.vertcat(tk, xk)), t, xx, hh, 4)[-1]]

        self.piece_step = PieceValues(self.tube, step, "closed_step", [x, h])

    @cached_property
    def step(self) -> ca.Function:
        """The plant's held-input step (the simulator's), for re-simulating undecided intervals."""
        system, disturbance = self._plant
        return system.step_function(disturbance.expr)

    @cached_property
    def z_step(self) -> ca.Function:
        """One RK4 step (4 substeps) of the tube's own ODE ż(t, z), for re-simulating the tube
        state of a held run between its ticks."""
        t, z, h = ca.SX.sym("t"), ca.SX.sym("z", self.nz), ca.SX.sym("h")
        return ca.Function("z_step", [t, z, h], [rk4_states(self.tube.rhs, t, z, h, 4)[-1]])

    # --- exact checks at points ---------------------------------------------------------------

    def clearance(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Signed distance of points x (N, n) at times t (N,) to the nearest obstacle."""
        if not self.obstacles:
            return np.full(x.shape[0], np.inf)
        return np.min([u.distance(x, t) for u in self.obstacles], axis=0)

    def abs_e(self, t, x, z) -> np.ndarray:
        if self.by_pieces:
            (e,) = self.e_point(t, x.T)
            return np.abs(e).max(axis=0)
        zz = z.T if self.nz else np.zeros((0, t.size))
        e = np.asarray(self.e_point.map(t.size)(t[None, :], x.T, zz).full())
        return np.abs(e).max(axis=0)

    # --- enclosures ---------------------------------------------------------------------------

    def enclose(self, a, b, xa, xb, ua, za, zb):
        """(x box, z box, ok) over the intervals [a, b] from the states at their ends."""
        n = self.spec.n
        w_box = (
            ()
            if self.exact_w
            else ((np.full((n, a.size), -self.w_bound), np.full((n, a.size), self.w_bound)),)
        )
        if self.sampled:
            start = (xa.T, xa.T)
            guess = hull(start, (xb.T, xb.T))
            box, ok = picard(self.rhs, a, b, start, guess, (ua.T, ua.T), *w_box)
            zbox = hull((za.T, za.T), (zb.T, zb.T))
            return box, zbox, ok
        Xa = np.hstack([xa, za]).T
        Xb = np.hstack([xb, zb]).T
        box, ok = picard(self.rhs, a, b, (Xa, Xa), hull((Xa, Xa), (Xb, Xb)), *w_box)
        return (box[0][:n], box[1][:n]), (box[0][n:], box[1][n:]), ok

    def clear_of_obstacles(self, a, b, xbox, ok):
        """Intervals proven free of obstacles."""
        good = ok.copy()
        for u in self.obstacles:  # the state box of each interval against the obstacle over it
            with np.errstate(invalid="ignore"):
                sep = u.separation(xbox[0].T, xbox[1].T, a, b)
            good &= np.where(np.isnan(sep), -np.inf, sep) > 0
        return good

    def inside_tube(self, a, b, xbox, zbox, ok):
        """Intervals proven to keep |e| < 1 (tube methods)."""
        good = ok.copy()
        if good.any():
            (elo, ehi), *_ = self.e_box((a, b), xbox, zbox)
            good &= np.all((elo > -1) & (ehi < 1), axis=0)
        return good

    # --- re-simulation ------------------------------------------------------------------------

    def fine_states(self, a, b, xa, ua, za, m: int, k: int = 1):
        """States (and z) at m equally spaced times in (a, b] for every interval, shape (M, m, ·).

        k RK4 steps of (b - a)/(m k) (4 substeps each) per sub-interval from the interval's start
        state, for all intervals at once: a finer simulation of the same run.
        """
        steps = m * k
        h = (b - a) / steps
        if self.sampled:
            fn = self.step.map(a.size)
            zfn = self.z_step.map(a.size) if self.nz else None
            n = self.spec.n
            X = np.hstack([xa, za]).T

            def advance(tj, X):
                # The plant with u held; the tube state by its own ODE (the tube is a function
                # of time: between ticks it is where the tube's ODE has it, as at the ticks).
                x_next = np.asarray(fn(tj[None, :], X[:n], ua.T, h[None, :]).full())
                if zfn is None:
                    return x_next
                return np.vstack([x_next, np.asarray(zfn(tj[None, :], X[n:], h[None, :]).full())])

        else:
            X = np.hstack([xa, za]).T
            # Intervals inside one piece (every stage time too) step on that piece's form; the
            # few that a break cuts (all of them without pieces), on the whole expression.
            if self.by_pieces:
                pieces = self.piece_step.pieces
                inside = piece_of(pieces, a) == piece_of(pieces, b + 8 * np.spacing(np.abs(b)))
            else:
                inside = np.zeros(a.size, dtype=bool)
            sel, cut = np.flatnonzero(inside), np.flatnonzero(~inside)
            fn = self.closed_step.map(cut.size) if cut.size else None

            def advance(tj, X):
                nxt = np.empty_like(X)
                if sel.size:
                    nxt[:, sel] = self.piece_step(tj[sel], X[:, sel], h[None, sel])[0]
                if cut.size:
                    nxt[:, cut] = np.asarray(fn(tj[None, cut], X[:, cut], h[None, cut]).full())
                return nxt

        out = []
        for j in range(steps):
            X = advance(a + j * h, X)
            if (j + 1) % k == 0:
                out.append(X.T)
        out = np.stack(out, axis=1)
        n = self.spec.n
        return out[:, :, :n], out[:, :, n:]

    def faithful_states(self, a, b, xa, ua, za, xb, zb, m: int, k, tol: float):
        """:meth:`fine_states` that reproduce the run, and the steps per sub-interval they took.

        Interval i is stepped with k[i] steps per sub-interval; its re-simulated end must meet the
        state it refines (xb, zb) to ``tol`` relative to 1 + |x|. An interval that misses it (a
        fixed step too long for a stiff closed loop diverges) is stepped again with 4× as many
        steps, up to :data:`MAX_STEPS_PER_SUB`. Returns (xs, zs, faithful (M,) bool, k (M,)).

        Where the disturbance jumps in time inside an interval, the state refined was itself
        stepped across the jump by fixed RK4 steps no longer than the interval, which moves it by
        up to (b - a)·|Δw_i| in x_i however fine the re-simulation is; that much more is allowed
        there (a diverging re-simulation misses it by far more).
        """
        k = np.broadcast_to(np.asarray(k, dtype=int), a.shape).copy()
        xs = np.empty((a.size, m, xa.shape[1]))
        zs = np.empty((a.size, m, za.shape[1]))
        ref = np.hstack([xb, zb])
        jump = self.disturbance.jumps_in(a, b) * (b - a)[:, None]
        slack = np.hstack([jump, np.zeros_like(zb)])
        todo = np.arange(a.size)
        ok = np.zeros(a.size, dtype=bool)
        while todo.size:
            for kk in np.unique(k[todo]):
                sel = todo[k[todo] == kk]
                xs[sel], zs[sel] = self.fine_states(a[sel], b[sel], xa[sel], ua[sel], za[sel], m, int(kk))
            end = np.concatenate([xs[todo, -1], zs[todo, -1]], axis=1)
            with np.errstate(invalid="ignore"):
                err = np.abs(end - ref[todo])
                hit = np.all(err <= tol * (1.0 + np.abs(ref[todo])) + slack[todo], axis=1)
                hit &= np.all(np.isfinite(xs[todo]), axis=(1, 2))
            ok[todo] = hit
            todo = todo[~hit & (4 * k[todo] <= MAX_STEPS_PER_SUB)]
            k[todo] *= 4
        return xs, zs, ok, k


def _window(win, a, b):
    """The time window ``win`` (or None) grown to hold the intervals [a_i, b_i]."""
    lo, hi = float(np.min(a)), float(np.max(b))
    return (lo, hi) if win is None else (min(win[0], lo), max(win[1], hi))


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
        tube = None if getattr(controller, "tube", None) is None else False
        return InterSample(True, True, False, tube, -np.inf, np.inf, t.size, 0, (float(t[0]), float(t[-1])))
    prob = _Problem(spec, system, disturbance, controller, sampled)
    nz = prob.nz
    has_tube = prob.tube is not None
    z = traj.z if traj.z is not None and nz else np.zeros((t.size, 0))
    clear_pts = prob.clearance(x, t)
    min_clear = float(clear_pts.min())
    collided = bool(min_clear <= 0)
    max_e = None
    left = False
    if has_tube:
        ae = prob.abs_e(t, x, z)
        max_e = float(ae.max())
        left = bool(max_e >= 1)
    points = t.size
    a, b = t[:-1], t[1:]
    xa, xb, ua = x[:-1], x[1:], u[:-1]
    za, zb = z[:-1], z[1:]
    depth = 0
    refined = 0
    budget = max(MAX_REFINED, REFINED_PER_INTERVAL * a.size)
    split, max_depth = (SPLIT_HELD, MAX_DEPTH_HELD) if sampled else (SPLIT, MAX_DEPTH)
    steps = np.ones(a.size, dtype=int)  # RK4 steps per sub-interval of each interval's re-simulation
    undecided = None  # obstacles not decided on this window
    whys: list[str] = []
    tube_open = False  # some interval's |e| < 1 not decided
    while a.size and not collided:
        xbox, zbox, ok = prob.enclose(a, b, xa, xb, ua, za, zb)
        obs_ok = prob.clear_of_obstacles(a, b, xbox, ok)
        # Once the run has left its tube, only the obstacles still need deciding.
        tube_ok = prob.inside_tube(a, b, xbox, zbox, ok) if has_tube and not left else np.ones_like(ok)
        bad = np.flatnonzero(~(obs_ok & tube_ok))
        if bad.size == 0:
            break
        if depth >= max_depth or refined + bad.size > budget:
            obs_bad = bad[~obs_ok[bad]]
            if obs_bad.size:
                undecided = _window(undecided, a[obs_bad], b[obs_bad])
                whys.append(
                    f"refinement depth reached: intervals of dt/{split**max_depth}"
                    if depth >= max_depth
                    else f"refinement budget exhausted: {budget} intervals re-simulated"
                )
            tube_open |= bool(np.any(~tube_ok[bad]))
            break
        refined += bad.size
        a, b, xa, xb, ua, za, zb, steps = (v[bad] for v in (a, b, xa, xb, ua, za, zb, steps))
        # The continuous closed loop's first re-simulation must meet the run's samples; a held
        # input has no feedback inside its interval (nothing stiff to diverge), and a deeper level
        # refines a re-simulation: there only a divergence is caught.
        tol = RESIM_TOL if depth == 0 and not sampled else DIVERGED_TOL
        xs, zs, faithful, steps = prob.faithful_states(a, b, xa, ua, za, xb, zb, split, steps, tol)
        if not faithful.all():
            # The re-simulation does not reproduce the run there (the fixed steps diverge on a
            # stiff loop even at MAX_STEPS_PER_SUB): its points are not the run's, so nothing is
            # concluded from them; those intervals stay undecided.
            lost = np.flatnonzero(~faithful)
            undecided = _window(undecided, a[lost], b[lost])
            whys.append("the re-simulation did not reproduce the run")
            tube_open = has_tube
            keep = (a, b, xa, xb, ua, za, zb, xs, zs, steps)
            a, b, xa, xb, ua, za, zb, xs, zs, steps = (v[faithful] for v in keep)
            if not a.size:
                break
        frac = np.arange(1, split + 1) / split
        ts = a[:, None] + (b - a)[:, None] * frac[None, :]
        ts[:, -1] = b
        flat_x = xs.reshape(a.size * split, xs.shape[-1])
        flat_z = zs.reshape(a.size * split, zs.shape[-1])
        cl = prob.clearance(flat_x, ts.ravel())
        min_clear = min(min_clear, float(cl.min()))
        collided |= bool(cl.min() <= 0)
        if has_tube:
            ae = prob.abs_e(ts.ravel(), flat_x, flat_z)
            max_e = max(max_e, float(ae.max()))
            left |= bool(ae.max() >= 1)
        points += flat_x.shape[0]
        starts = np.concatenate([a[:, None], ts[:, :-1]], axis=1)
        x_starts = np.concatenate([xa[:, None, :], xs[:, :-1]], axis=1)
        z_starts = np.concatenate([za[:, None, :], zs[:, :-1]], axis=1)
        a, b = starts.ravel(), ts.ravel()
        xa, xb = x_starts.reshape(flat_x.shape), flat_x
        ua = np.repeat(ua, split, axis=0)
        steps = np.repeat(steps, split)
        za, zb = z_starts.reshape(flat_z.shape), flat_z
        depth += 1
    proven = undecided is None and not collided
    # A collision ends the check: the tube is then proven only if nothing was left to decide.
    tube_proven = None if not has_tube else bool(not left and not tube_open and (not collided or a.size == 0))
    why = "; ".join(dict.fromkeys(whys))
    # Shorter output intervals decide what stayed undecided at the depth limit or was not
    # reproduced (steps too long for a stiff loop); they do not help a check out of budget.
    if undecided is not None and not sampled and "budget" not in why:
        why += (
            f"; a smaller output step than {float(np.median(np.diff(t))):.3g} s may decide it "
            "(simulation.dt; a study's continuous rows use its period)"
        )
    return InterSample(collided, left, proven, tube_proven, min_clear, max_e, points, refined, undecided, why)
