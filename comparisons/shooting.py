"""What the robots' nonlinear MPCs share (:mod:`comparisons.unicycle`, :mod:`comparisons.second_order`).

Both are multiple shooting on a grid whose first interval is the control period, with one slack per
state row and obstacle rows at every node and at interior points of every interval; what differs
(the model, the constraints, the cost, the parameters, the cold guess and the observer) stays in
each module. Here: the pieces of the symbolic NLP (the constraint rows, the obstacle covers'
rows and parameters, the decision vector's layout), the solvers' build, and the loop: a solve
warm-started from the previous plan moved onto the new grid, retried cold and then with IPOPT on
a failure, each solve's bookkeeping, and the held plan's input at every control call.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from comparisons.mpc import (
    FATROP_OPTIONS,
    FATROP_WARM_OPTIONS,
    IPOPT_OPTIONS,
    Decision,
    _FastCall,
    _merge,
    _nlp_serialized,
    _nlpsol,
    _solver_time,
)
from stt_sym.errors import SpecError

__all__ = [
    "SOLVERS",
    "Layout",
    "Rows",
    "ShootingMPC",
    "check_integer",
    "check_solver",
    "check_target_margin",
    "cover_symbols",
    "decision_symbols",
    "h_cover",
    "slack_cost",
]

SOLVERS = ("fatrop", "ipopt")


# --- the settings ---------------------------------------------------------------------------------


def check_integer(obj, key: str, lo: int) -> None:
    """``obj.key`` an integer (not a bool) >= lo, or a SpecError."""
    v = getattr(obj, key)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise SpecError(f"{type(obj).__name__}.{key}={v!r}: expected an integer >= {lo}")


def check_target_margin(obj) -> None:
    if not 0 <= obj.target_margin < 1:
        raise SpecError(
            f"{type(obj).__name__}.target_margin={obj.target_margin!r}: expected a fraction in [0, 1)"
        )


def check_solver(obj) -> None:
    if obj.solver not in SOLVERS:
        raise SpecError(f"{type(obj).__name__}.solver={obj.solver!r}: expected one of {', '.join(SOLVERS)}")


# --- the symbolic NLP -----------------------------------------------------------------------------


class Rows:
    """The constraint rows g of an NLP with their bounds, and which of them are equalities."""

    def __init__(self) -> None:
        self.parts, self.lbg, self.ubg, self.eq = [], [], [], []

    def add(self, expr, lo, hi) -> None:
        expr = ca.vec(expr)
        m = expr.numel()
        lo = np.broadcast_to(np.asarray(lo, float), (m,))
        hi = np.broadcast_to(np.asarray(hi, float), (m,))
        self.parts.append(expr)
        self.lbg.extend(lo.tolist())
        self.ubg.extend(hi.tolist())
        self.eq.extend((lo == hi).tolist())

    def terminal(self, on, lo, hi, x, s, dims: int) -> None:
        """The terminal set from t_c on, one slack per dimension: on·(lo − p) ≤ s, on·(p − hi) ≤ s."""
        for i in range(dims):
            self.add(on * (lo[i] - x[i]) - s[i], -np.inf, 0.0)
            self.add(on * (x[i] - hi[i]) - s[i], -np.inf, 0.0)

    def obstacles(self, covers, pts, cen, grow, s, first: int) -> None:
        """Every cover clear of every point (cen[i][o], grow[i] at the point i), each row with its
        own slack from s[first] on; then all the slacks s ≥ 0."""
        j = first
        for o, cover in enumerate(covers):
            for i, pt in enumerate(pts):
                self.add(h_cover(cover, pt, cen[i][o], grow[i]) + s[j], 0.0, np.inf)
                j += 1
        self.add(s, 0.0, np.inf)

    def built(self, w_parts, P, J, layout: Layout) -> dict:
        """The NLP and what the solvers need of it (what a subclass's ``_symbolic`` returns)."""
        nlp = {"x": ca.vertcat(*w_parts), "p": P, "f": J, "g": ca.vertcat(*self.parts)}
        return {
            "nlp": nlp,
            "lbg": np.array(self.lbg, float),
            "ubg": np.array(self.ubg, float),
            "eq": self.eq,
            "layout": layout.arrays(),
        }


class Layout:
    """Where each stage's state, input and slacks stand in the decision vector."""

    def __init__(self) -> None:
        self.off = 0
        self.parts = {"x": [], "u": [], "s": []}

    def stage(self, n_x: int, n_u: int, n_s: int) -> None:
        off = self.off
        self.parts["x"].append(np.arange(off, off + n_x))
        self.parts["u"].append(np.arange(off + n_x, off + n_x + n_u))
        self.parts["s"].append(np.arange(off + n_x + n_u, off + n_x + n_u + n_s))
        self.off += n_x + n_u + n_s

    def final(self, n_x: int, n_s: int) -> None:
        off = self.off
        self.parts["x"].append(np.arange(off, off + n_x))
        self.parts["s"].append(np.arange(off + n_x, off + n_x + n_s))

    def arrays(self) -> dict:
        return {key: np.array(v) if key != "s" else np.concatenate(v) for key, v in self.parts.items()}


def h_cover(cover, p, c, grow_by):
    """A cover's superellipse, centred at c and grown by grow_by, at the position p (≥ 0: clear)."""
    acc = 0
    for jj, i in enumerate(cover.dims):
        a = float(cover.axes[jj]) + grow_by
        acc = acc + (((p[i] - c[jj]) / a) ** 2) ** (cover.p / 2)
    return (acc + 1e-16) ** (1.0 / cover.p) - 1.0


def cover_symbols(covers, n_rows: list[int]):
    """The covers' centres and growths at every obstacle row, as NLP parameters:
    (cen[k][i][o], grow[k][i], the centres flat, the growths flat)."""
    stages = range(len(n_rows))
    cen = [
        [[ca.SX.sym(f"c{k}_{i}_{o}", len(c.dims)) for o, c in enumerate(covers)] for i in range(n_rows[k])]
        for k in stages
    ]
    grow = [[ca.SX.sym(f"g{k}_{i}") for i in range(n_rows[k])] for k in stages]
    flat_c = [c for k in stages for i in range(n_rows[k]) for c in cen[k][i]]
    flat_g = [g for k in stages for g in grow[k]]
    return cen, grow, flat_c, flat_g


def decision_symbols(N: int, n_x: int, n_u: int, n_s: list[int]):
    """The states X[0..N], inputs U[0..N−1] and slacks Sl[0..N] of the decision vector."""
    X = [ca.SX.sym(f"x{k}", n_x) for k in range(N + 1)]
    U = [ca.SX.sym(f"u{k}", n_u) for k in range(N)]
    Sl = [ca.SX.sym(f"s{k}", n_s[k]) for k in range(N + 1)]
    return X, U, Sl


def slack_cost(l1, l2, s):
    """The L1 + L2 penalty of a stage's slacks."""
    return l1 * ca.sum1(s) + l2 * ca.dot(s, s)


# --- the controller -------------------------------------------------------------------------------


class ShootingMPC:
    """The loop of a robot's multiple-shooting MPC ``u = mpc(t, x)``.

    A subclass calls :meth:`_setup`, :meth:`_target_set` and :meth:`_observer`, sets
    ``solver_name``, ``_checks`` (interior points per interval), ``covers``, ``u_lo``, ``u_hi``,
    ``n_u`` (the inputs) and ``n_dhat`` (the disturbance estimate), calls :meth:`_compile` with its
    built NLP, and provides
    ``_interior_times``, ``_parameters``, ``cold_guess`` and ``_residual`` (the observer's).
    """

    #: The prefix of the solvers' names.
    nlp_name = "shooting_mpc"

    def _setup(self, spec, settings, robot, w_max: float | None, period: float) -> None:
        """The task, the grid (the first interval the control period, the others max(dt, period))
        and the disturbance bound."""
        self.spec, self.settings = spec, settings
        self.robot = robot
        self.w_max = float(spec.disturbance.bound if w_max is None else w_max)
        self.period = period
        self.N = N = settings.intervals
        self.h = np.array([self.period] + [max(settings.dt, self.period)] * (N - 1))
        self.tau = np.concatenate([[0.0], np.cumsum(self.h)])

    def _target_set(self) -> None:
        """T shrunk by ``target_margin`` of its half-widths (the terminal set)."""
        spec, st = self.spec, self.settings
        half = 0.5 * (spec.target.hi_array - spec.target.lo_array)
        self.t_lo = spec.target.lo_array + st.target_margin * half
        self.t_hi = spec.target.hi_array - st.target_margin * half

    def _observer(self) -> None:
        st = self.settings
        self.observer_time = st.observer_periods * self.period
        if st.observer:
            self.name = f"{self.name}, offset-free"

    # --- the NLP --------------------------------------------------------------------------------

    def _n_rows(self, k: int) -> int:
        """Obstacle rows of stage k: its node (k ≥ 1) and the interior points of its interval (k < N)."""
        return (1 if k >= 1 else 0) + (self._checks if k < self.N else 0)

    def _row_times(self) -> np.ndarray:
        """Prediction times of every obstacle row, in the NLP's order."""
        out = []
        for k in range(self.N + 1):
            if k >= 1:
                out.append(self.tau[k])
            if k < self.N:
                out += self._interior_times(k)
        return np.array(out)

    def _compile(self, built: dict) -> None:
        """The cold and warm solvers of the built NLP (IPOPT's only when it is first needed)."""
        st, solver = self.settings, self.solver_name
        self._nlp, self._lbg, self._ubg, self._eq = built["nlp"], built["lbg"], built["ubg"], built["eq"]
        self._layout = built["layout"]
        opts = dict(FATROP_OPTIONS if solver == "fatrop" else IPOPT_OPTIONS)
        if solver == "fatrop":
            opts["equality"] = self._eq
        warm = _merge(opts, FATROP_WARM_OPTIONS) if solver == "fatrop" else opts
        if built.get("serialized") is None and st.jit:
            built["serialized"] = _nlp_serialized(self._nlp)
        c0 = time.perf_counter()
        cold, how = _nlpsol(self.nlp_name, solver, self._nlp, opts, st.jit, built.get("serialized"))
        self._cold = self._fast(cold)
        self._warm = (
            self._cold
            if warm == opts
            else self._fast(
                _nlpsol(self.nlp_name, solver, self._nlp, warm, st.jit, built.get("serialized"))[0]
            )
        )
        self.build_note = f"{solver} solver {how} in {time.perf_counter() - c0:.2f} s"
        self._ipopt = None

    def _fast(self, solver) -> _FastCall:
        f = _FastCall(solver)
        f.arg("lbg")[:] = self._lbg
        f.arg("ubg")[:] = self._ubg
        return f

    # --- the loop ---------------------------------------------------------------------------------

    def reset(self) -> None:
        self._w = None
        self._t_plan = None
        self.decisions: list[Decision] = []
        self.max_slack: list[float] = []
        self.fallbacks: list[tuple[float, str]] = []
        self.dhat = np.zeros(self.n_dhat)
        self._prev = None

    @property
    def failures(self) -> int:
        return sum(not d.success for d in self.decisions)

    def _unpack(self, w):
        return w[self._layout["x"]], w[self._layout["u"]]

    def _pack(self, X, U):
        w = np.zeros(self._nlp["x"].numel())
        w[self._layout["x"]], w[self._layout["u"]] = X, U
        return w

    def _moving(self, t: float):
        """The parameters that move with t: the terminal set's activity per node, the covers'
        centres and their growths at every obstacle row."""
        active = ((t + self.tau) >= self.spec.t_c - 1e-9).astype(float)
        times = t + self._row_times()
        cen = [c.center_at(tt) for tt in times for c in self.covers]
        grow = self.radius(self._row_times())
        return active, cen, grow

    @staticmethod
    def _flat(parts) -> np.ndarray:
        return np.concatenate([np.asarray(p, dtype=float).ravel() for p in parts])

    def _shifted(self, t: float, x: np.ndarray) -> np.ndarray:
        X, U = self._unpack(self._w)
        old, new = self._t_plan + self.tau, t + self.tau
        Xn = np.column_stack([np.interp(new, old, X[:, i]) for i in range(X.shape[1])])
        mid = t + 0.5 * (self.tau[:-1] + self.tau[1:])
        idx = np.clip(np.searchsorted(old, mid, side="right") - 1, 0, self.N - 1)
        Xn[0] = x
        return self._pack(Xn, U[idx])

    def _run(self, fast, w0, p, label):
        try:
            if fast is None:
                if self._ipopt is None:
                    self._ipopt = ca.nlpsol(f"{self.nlp_name}_ipopt", "ipopt", self._nlp, IPOPT_OPTIONS)
                res = self._ipopt(x0=w0, p=p, lbg=self._lbg, ubg=self._ubg)
                stats = self._ipopt.stats()
                w = np.asarray(res["x"].full()).ravel()
            else:
                fast.arg("x0")[:] = w0
                fast.arg("p")[:] = p
                fast()
                stats = fast.stats()
                w = fast.out("x").copy()
        except RuntimeError as exc:
            return False, f"{label}: exception {str(exc).strip().splitlines()[-1][:80]}", None, math.nan
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
        return ok, f"{label}: {stats.get('return_status', '?')}", w, _solver_time(stats)

    def solve(self, t: float, x: np.ndarray) -> bool:
        st = self.settings
        have = self._w is not None
        warm = self._shifted(t, x) if (have and st.warm_start) else None
        p = self._parameters(t, x)
        solver = self.solver_name
        attempts = [(self._warm if warm is not None else self._cold, warm, solver)]
        if st.retry:
            if warm is not None:
                attempts.append((self._cold, None, f"{solver} (cold)"))
            if solver != "ipopt" and getattr(st, "ipopt_retry", True):
                attempts.append((None, warm, "ipopt"))
        c0, p0 = time.perf_counter(), time.process_time()
        ok, status, native, tries = False, "", 0.0, -1
        for fast, w0, label in attempts:
            tries += 1
            ok, status, w, nat = self._run(fast, self.cold_guess(t, x) if w0 is None else w0, p, label)
            native += nat
            if ok:
                break
        self.decisions.append(
            Decision(
                float(t), status, ok, time.perf_counter() - c0, tries, 0, time.process_time() - p0, native
            )
        )
        if ok:
            self._w, self._t_plan = w, float(t)
            self.max_slack.append(float(w[self._layout["s"]].max()))
            return True
        self.fallbacks.append((float(t), status))
        return False

    def _observe(self, t: float, x: np.ndarray) -> None:
        """d̂ from the one-tick residual of the model with the applied input, filtered with the
        time constant ``observer_time``."""
        if self._prev is None:
            return
        t0, x0, u0 = self._prev
        dt = t - t0
        if dt <= 1e-12:
            return
        resid = self._residual(dt, x0, u0, x)
        a = 1.0 - math.exp(-dt / self.observer_time)
        self.dhat = self.dhat + a * (resid - self.dhat)

    def __call__(self, t: float, x) -> np.ndarray:
        t, x = float(t), np.asarray(x, dtype=float).ravel()
        if not np.all(np.isfinite(x)):
            return np.zeros(self.n_u)
        if self.settings.observer:
            self._observe(t, x)
        self.solve(t, x)
        if self._w is None:
            u = np.zeros(self.n_u)
        else:
            _X, U = self._unpack(self._w)
            k = int(
                np.clip(np.searchsorted(self._t_plan + self.tau, t + 1e-9, side="right") - 1, 0, self.N - 1)
            )
            u = U[k].copy()
        u = np.clip(u, self.u_lo, self.u_hi)
        self._prev = (t, x.copy(), u.copy())
        return u

    # --- the worst-case disturbance for this method (stt_sym.task.disturbances.Worst) ----------
    # A subclass provides ``_worst_lift(x, v_pos)`` (a direction of the position as a direction of
    # w on the state), ``_worst_cost(t, x)`` (up its cost-to-go), ``_worst_drift()`` (the
    # position's drift under w̄ over one decision period) and ``_worst_cost_key()``.

    @property
    def worst_near(self) -> float:
        """ν = r̄ + the drift of one decision period: the margin within which the worst push goes
        for a row (r̄ = r(τ_N) the largest position tightening)."""
        return float(self.radius(self.tau[-1])) + self._worst_drift()

    def worst_push(self, t, x):
        """The robot MPC's hardest push, as a CasADi expression of symbolic t and x (its plant
        analogue: :meth:`comparisons.mpc.MPCController.worst_push`): down the gradient of its
        nearest soft row where the error can reach it before the next decision, up its cost-to-go
        elsewhere. The rows are those of the plan's first node on the position p: every obstacle
        cover grown by the hold and body margins and r(τ₁) (a moving one's where it is at t),
        h_j(t, p) ≥ 0, and from t_c on T's shrunk faces (the terminal set). Each margin in w's box
        norm on the position, μ_j = h_j / ‖∂h_j/∂p‖₁ (a face's is its distance); where the
        smallest is below ν (:attr:`worst_near`), v is −∂h_{j*}/∂p carried to the state by
        ``_worst_lift`` (the unicycle: on x, y, the heading 0 as no row depends on it to first
        order; the double integrator: on the accelerations, where ḧ_j gains ∂h_j/∂p · w), and
        w = w̄ sign(v) lowers h_{j*} fastest. Finite everywhere: μ's denominator is floored."""
        fn = getattr(self, "_worst_fn", None)
        if fn is None:
            ts, xs = ca.SX.sym("t"), ca.SX.sym("x", self.robot.n)
            fn = ca.Function(f"{self.nlp_name}_worst_push", [ts, xs], [self._worst_push(ts, xs)])
            self._worst_fn = fn
        return fn(t, x)

    def _worst_push(self, t, x):
        k = self.robot.k
        p = x[:k]
        r1 = float(self.radius(self.tau[1]))
        rows = []
        for c in self.covers:
            h = h_cover(c, p, c.center_expr(t), r1)
            dh = ca.gradient(h, p)
            rows.append((h / ca.fmax(ca.sum1(ca.fabs(dh)), 1e-12), -dh))
        late = t >= self.spec.t_c - 1e-9  # the terminal rows hold from t_c on
        eye = np.eye(k)
        for i in range(k):
            for bound, side in ((float(self.t_lo[i]), -1.0), (float(self.t_hi[i]), 1.0)):
                rows.append((ca.if_else(late, side * (bound - p[i]), 1e30), ca.DM(side * eye[i])))
        best_m, best_v = rows[0]
        for m, v in rows[1:]:
            lower = m < best_m
            best_m = ca.if_else(lower, m, best_m)
            best_v = ca.if_else(lower, v, best_v)
        return ca.if_else(best_m < self.worst_near, self._worst_lift(x, best_v), self._worst_cost(t, x))

    def worst_key(self) -> tuple:
        """The push's numbers: the covers and their growth at the first node, ν, T's rows, t_c,
        the cost-to-go's."""
        covers = tuple(
            (c.name, c.dims, c.center.tobytes(), c.axes.tobytes(), float(c.p), c.obstacle)
            for c in self.covers
        )
        return (
            f"{self.nlp_name} nearest soft row, else its cost-to-go",
            self.robot.key,
            covers,
            (float(self.radius(self.tau[1])), self.worst_near, float(self.spec.t_c)),
            self.t_lo.tobytes(),
            self.t_hi.tobytes(),
            self._worst_cost_key(),
        )

    def _fallback_notes(self) -> list[str]:
        if not self.fallbacks:
            return []
        return [f"MPC: {len(self.fallbacks)} of {len(self.decisions)} solves failed (previous plan kept)"]
