"""Control-affine systems ẋ = f(x) + g(x) u + w (paper eq. (sysdyn)).

The controller never sees f or g: they exist here only to *simulate* the plant, to state the
assumption the guarantee needs (Assumption 2: the symmetric part g_s(x) is uniformly positive
definite on the region the tube can visit) and to export the model to python-control and C.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError

if TYPE_CHECKING:
    from stt_sym.spec import Spec

__all__ = ["SYSTEM_NAMES", "ControlAffineSystem", "make_system", "rk4_states", "system_for"]


def rk4_states(f: Callable, t, x, h, substeps: int) -> list:
    """States after each of ``substeps`` classical RK4 steps of h/substeps for ẋ = f(t, x).

    The one fixed-step scheme of the project: the sampled-data plant, its C export, the MPC's
    prediction and the reference's shooting intervals all use it.
    """
    hs = h / substeps
    xk, out = x, []
    for i in range(substeps):
        tk = t + i * hs
        k1 = f(tk, xk)
        k2 = f(tk + hs / 2, xk + hs / 2 * k1)
        k3 = f(tk + hs / 2, xk + hs / 2 * k2)
        k4 = f(tk + hs, xk + hs * k3)
        xk = xk + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(xk)
    return out


@dataclass(frozen=True)
class ControlAffineSystem:
    """ẋ = f(x) + g(x) u + w with f, g given as CasADi expression builders.

    Parameters
    ----------
    name : str
    n : int
        State (and input) dimension.
    f, g : callable
        ``f(x) -> (n,)`` and ``g(x) -> (n, n)`` for a CasADi ``SX``/``MX`` column ``x``.
    region_lo, region_hi : tuple of float
        Open box on which Assumption 2 holds (``±inf`` where unrestricted). A tube must stay inside.
    description : str
    """

    name: str
    n: int
    f: Callable[[ca.SX], ca.SX]
    g: Callable[[ca.SX], ca.SX]
    region_lo: tuple[float, ...]
    region_hi: tuple[float, ...]
    description: str = ""

    def xdot(self, x, u, w=None):
        """The one place the dynamics are written: f(x) + g(x) u + w."""
        out = self.f(x) + ca.mtimes(self.g(x), u)
        return out if w is None else out + w

    @property
    def dynamics(self) -> ca.Function:
        """CasADi Function ``xdot(x, u, w)``."""
        x, u, w = (ca.SX.sym(s, self.n) for s in "xuw")
        return ca.Function(f"{self.name}_xdot", [x, u, w], [self.xdot(x, u, w)], ["x", "u", "w"], ["xdot"])

    def step_function(
        self, w: Callable | None = None, substeps: int = 4, name: str = "plant_step"
    ) -> ca.Function:
        """``name(t, x, u, h) -> x_next``: RK4 (``substeps``) from t to t + h with u held and w(t) added."""
        t, x, u, h = ca.SX.sym("t"), ca.SX.sym("x", self.n), ca.SX.sym("u", self.n), ca.SX.sym("h")
        x_next = rk4_states(lambda tt, xx: self.xdot(xx, u, None if w is None else w(tt)), t, x, h, substeps)[
            -1
        ]
        return ca.Function(name, [t, x, u, h], [x_next], ["t", "x", "u", "h"], ["x_next"])

    def g_s_min_eig(self, x: np.ndarray) -> float:
        """λ_min of the symmetric part g_s(x) (Assumption 2) at one state."""
        xs = ca.SX.sym("x", self.n)
        G = ca.Function("g", [xs], [self.g(xs)])(np.asarray(x, dtype=float)).full()
        return float(np.linalg.eigvalsh(0.5 * (G + G.T)).min())

    def check_spec(self, spec: Spec) -> None:
        """Refuse tasks that break this model's assumptions (dimension, region of Assumption 2)."""
        if spec.n != self.n:
            raise SpecError(
                f"system.model={self.name!r}: has {self.n} states but the sets have {spec.n} dimensions"
            )
        for label, box in (("initial", spec.initial), ("target", spec.target)):
            for i in range(self.n):
                lo, hi = self.region_lo[i], self.region_hi[i]
                if not (lo < box.lo[i] and box.hi[i] < hi):
                    raise SpecError(
                        f"{label}: [{box.lo[i]:g}, {box.hi[i]:g}] in x{i + 1} leaves the region "
                        f"({lo:.4g}, {hi:.4g}) where model {self.name!r} satisfies Assumption 2"
                    )

    def to_control(self):
        """This plant as a python-control ``NonlinearIOSystem`` with inputs ``u`` then ``w``."""
        import control

        fun = self.dynamics
        n = self.n

        def updfcn(t, x, uw, params):
            uw = np.asarray(uw, dtype=float).reshape(-1)
            return fun(x, uw[:n], uw[n:]).full().ravel()

        return control.nlsys(
            updfcn,
            None,
            states=[f"x[{i}]" for i in range(n)],
            inputs=[f"u[{i}]" for i in range(n)] + [f"w[{i}]" for i in range(n)],
            outputs=[f"x[{i}]" for i in range(n)],
            name=self.name,
        )


def _omni(n: int) -> ControlAffineSystem:
    if n != 3:
        raise SpecError(f"system.model='omni': has 3 states (x1, x2, heading); the sets have {n}")

    def g(x):
        c, s = ca.cos(x[2]), ca.sin(x[2])
        return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))

    half_pi = float(np.pi / 2)
    return ControlAffineSystem(
        "omni",
        3,
        lambda x: 0 * x,
        g,
        (-np.inf, -np.inf, -half_pi),
        (np.inf, np.inf, half_pi),
        "omnidirectional robot (paper eq. (omni_dyn)); g_s = diag(cos x3, cos x3, 1) > 0 for |x3| < π/2",
    )


def _integrator(n: int) -> ControlAffineSystem:
    return ControlAffineSystem(
        "integrator",
        n,
        lambda x: 0 * x,
        lambda x: ca.DM.eye(n),
        (-np.inf,) * n,
        (np.inf,) * n,
        f"{n}-D single integrator ẋ = u + w",
    )


def _skewed_integrator(n: int) -> ControlAffineSystem:
    """g(x) = diag(1 + 0.5 sin² x_i) + 0.4 (J - Jᵀ): not symmetric, not I; g_s ≥ I."""
    J = np.triu(np.ones((n, n)), 1)
    skew = ca.DM(0.4 * (J - J.T))

    def g(x):
        return ca.diag(1 + 0.5 * ca.sin(x) ** 2) + skew

    return ControlAffineSystem(
        "skewed-integrator",
        n,
        lambda x: 0 * x,
        g,
        (-np.inf,) * n,
        (np.inf,) * n,
        f"{n}-D integrator with state-dependent, non-symmetric input gain g(x) ≠ I",
    )


def _van_der_pol(n: int) -> ControlAffineSystem:
    if n != 2:
        raise SpecError(f"system.model='van-der-pol': has 2 states; the sets have {n}")

    def f(x):
        mu = 1.0
        return ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0])

    def g(x):
        return ca.diag(ca.vertcat(1 + 0.3 * ca.cos(x[0]), 1 + 0.3 * ca.sin(x[1])))

    return ControlAffineSystem(
        "van-der-pol",
        2,
        f,
        g,
        (-np.inf,) * 2,
        (np.inf,) * 2,
        "Van der Pol oscillator (μ = 1) with state-dependent input gain; drift unknown to the controller",
    )


_BUILDERS = {
    "omni": _omni,
    "integrator": _integrator,
    "skewed-integrator": _skewed_integrator,
    "van-der-pol": _van_der_pol,
}
SYSTEM_NAMES = tuple(_BUILDERS)


def make_system(name: str, n: int) -> ControlAffineSystem:
    """Built-in system ``name`` with ``n`` states."""
    if name not in _BUILDERS:
        raise SpecError(f"system.model={name!r}: expected one of {', '.join(SYSTEM_NAMES)}")
    return _BUILDERS[name](n)


def system_for(spec: Spec) -> ControlAffineSystem:
    """The built-in system a task is posed for."""
    return make_system(spec.system.model, spec.n)
