"""The closed-form, approximation-free control law u = -κ ξ(x, t) ε(x, t) (paper eq. (control)),
and its bounded-gain variant for sampled-data (held-input) deployment.

    e_i = (2 x_i - (γ_U,i + γ_L,i)) / (γ_U,i - γ_L,i),   ε_i = ln((1 + e_i) / (1 - e_i)),
    ξ = 4 diag(1 / (γ_d,i (1 - e_i²))),   γ_d,i = γ_U,i - γ_L,i.

The law uses neither f nor g: only the tube and the measured state. Singular points (docs/design.md §2.10):
|e_i| ≥ 1 means the state has left the tube and the guarantee is already lost; the law then
saturates e at ±e_max (default 1 - 1e-9) so u stays finite, and raises the output ``violation``.
A non-finite input (NaN, ±inf) is mapped to the saturated value the same way and also flagged, and
γ_d is floored at 1e-12, so no NaN or inf can leave the Function for any input.

The barrier gain grows without bound as |e| → 1, which a held input cannot follow: for a control
period h the *bounded-gain* law u_i = -κ r_i sat(e_i) (r_i = γ_d,i / 2, sat clips to [-1, 1]) is
used instead, with κ chosen from h and the disturbance bound
(:func:`stt_sym.synthesis.law_design.design_law`). It is model-free too: only the tube and the
measured state. Both are written as |u_i| = scale(r_i) ψ(|e_i|)
for the sampled-data certificate (:class:`Law`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from stt_sym.tubes.base import Tube

__all__ = [
    "LAW_SHAPES",
    "Law",
    "STTController",
    "STTSettings",
    "bounded_law",
    "control_law",
    "law_expr",
    "soft_law",
    "tube_schedule",
]

_GAMMA_D_MIN = 1e-12
_FINITE_MAX = float(np.finfo(float).max)
#: The reported e is clipped to ±E_REPORT_MAX: equal to e wherever |e| is below it (every state a
#: robot can be in), finite for every input. A NaN e is reported as -E_REPORT_MAX (fmax returns
#: the non-NaN operand); the violation flag is computed from e itself, so such an input is flagged.
E_REPORT_MAX = 1e300
LAW_SHAPES = ("paper", "bounded", "feedforward", "soft")
#: Interior slope φ'(0) of the soft law (relative to the boundary's): the default of :class:`Law`.
SOFT_INTERIOR = 0.2


def _reported(e):
    """e as the controller reports it: finite for every input (:data:`E_REPORT_MAX`)."""
    return ca.fmin(ca.fmax(e, -E_REPORT_MAX), E_REPORT_MAX)


def control_law(x, gamma_l, gamma_u, kappa: float, e_max: float):
    """Symbolic u, e (unsaturated) and the violation flag for column expressions x, γ_L, γ_U."""
    gamma_d = ca.fmax(gamma_u - gamma_l, _GAMMA_D_MIN)
    e = (2 * x - (gamma_u + gamma_l)) / gamma_d
    # fmin/fmax return the non-NaN operand, so a NaN e saturates too (and is flagged below).
    e_sat = ca.fmin(ca.fmax(e, -e_max), e_max)
    eps = ca.log((1 + e_sat) / (1 - e_sat))
    xi = 4.0 / (gamma_d * (1 - e_sat**2))
    u = -kappa * xi * eps
    inside = ca.fabs(e) < 1  # false for NaN
    violation = 1 - ca.mmin(inside) if x.numel() else ca.DM(0)
    return u, _reported(e), violation


def bounded_law(x, gamma_l, gamma_u, kappa: float, e_max: float):
    """Bounded-gain law u_i = -κ r_i sat(e_i), r_i = (γ_U,i - γ_L,i)/2: |u_i| ≤ κ r_i everywhere.

    In the tube's normalised error e, one held step of length h moves e by -h κ g_ii sat(e) (plus
    the lumped disturbance), so κ h g_ii ≈ 1 is a dead-beat step and no gain exceeds κ h g_ii.
    ``e_max`` is unused (kept for the common signature); NaN inputs saturate and are flagged.
    """
    del e_max
    gamma_d = ca.fmax(gamma_u - gamma_l, _GAMMA_D_MIN)
    e = (2 * x - (gamma_u + gamma_l)) / gamma_d
    e_sat = ca.fmin(ca.fmax(e, -1.0), 1.0)
    u = -kappa * (0.5 * gamma_d) * e_sat
    inside = ca.fabs(e) < 1
    violation = 1 - ca.mmin(inside) if x.numel() else ca.DM(0)
    return u, _reported(e), violation


def soft_law(x, gamma_l, gamma_u, kappa: float, interior: float):
    """Feedback of the soft law: -κ φ(e_i), φ(e) = a e + (1 - a) e³ on [-1, 1], sat beyond.

    φ is odd and increasing, φ(±1) = ±1, with slope a (``interior``) at e = 0 rising to 3 - 2a at
    the boundary. κ is a force (input units), not a gain per width: |u_i - ċ_i| ≤ κ everywhere,
    the wall pushes with κ wherever it is, and the small-signal gain κ a / r_i is weak where the
    tube is wide, so a zero-mean disturbance may be left to average out there.
    """
    gamma_d = ca.fmax(gamma_u - gamma_l, _GAMMA_D_MIN)
    e = (2 * x - (gamma_u + gamma_l)) / gamma_d
    e_sat = ca.fmin(ca.fmax(e, -1.0), 1.0)
    phi = e_sat * (interior + (1.0 - interior) * e_sat**2)
    u = -kappa * phi
    inside = ca.fabs(e) < 1
    violation = 1 - ca.mmin(inside) if x.numel() else ca.DM(0)
    return u, _reported(e), violation


def law_expr(
    shape: str, x, gamma_l, gamma_u, kappa: float, e_max: float, cdot=None, interior: float = SOFT_INTERIOR
):
    """The law of ``shape`` as symbolic (u, e, violation).

    ``feedforward`` is the bounded-gain law plus the tube centre's own velocity,
    u_i = ċ_i - κ r_i sat(e_i): still free of f and g (ċ is the tube's), it leaves feedback to
    chase only the part of the tube's motion that the unknown gain g distorts. ``soft`` is the same
    feedforward with the soft feedback of :func:`soft_law` (slope ``interior`` at e = 0).
    ``cdot`` is ċ; where
    it is not finite (t = ±inf or NaN, a spline centre extrapolated until it overflows) it adds
    nothing, so u stays finite for every input as the other laws' u does.
    """
    if shape == "paper":
        return control_law(x, gamma_l, gamma_u, kappa, e_max)
    if shape == "bounded":
        return bounded_law(x, gamma_l, gamma_u, kappa, e_max)
    if shape in ("feedforward", "soft"):
        if shape == "soft":
            u, e, viol = soft_law(x, gamma_l, gamma_u, kappa, interior)
        else:
            u, e, viol = bounded_law(x, gamma_l, gamma_u, kappa, e_max)
        cdot = ca.if_else(ca.fabs(cdot) <= _FINITE_MAX, cdot, 0.0)  # false for NaN
        return u + cdot, e, viol
    raise ValueError(f"law={shape!r}: expected one of {', '.join(LAW_SHAPES)}")


@dataclass(frozen=True)
class Law:
    """A control law and its gain, in the form the sampled-data certificate reasons about.

    Per dimension |u_i| = scale(r_i) ψ(|e_i|) with sign opposite to e_i, where r_i is the tube's
    half-width: paper law scale = κ / r, ψ(e) = 4 atanh(e) / (1 - e²) (ψ'(0) = 4); bounded law
    scale = κ r, ψ(e) = min(e, 1). Both ψ are increasing and convex on [0, 1). The feedforward
    law is the bounded law's feedback plus ċ (:attr:`feedforward`); the soft law is ċ plus
    scale = κ (a force, independent of the width), ψ(e) = a e + (1 - a) e³ on [0, 1]
    (a = ``interior``), also convex.
    """

    shape: str = "paper"
    kappa: float = 1.0
    e_max: float = 1.0 - 1e-9
    interior: float = SOFT_INTERIOR

    def __post_init__(self):
        if self.shape not in LAW_SHAPES:
            raise ValueError(f"law={self.shape!r}: expected one of {', '.join(LAW_SHAPES)}")
        if not (np.isfinite(self.kappa) and self.kappa > 0):
            raise ValueError(f"kappa={self.kappa!r}: expected a finite gain > 0")
        if not (0 < self.interior <= 1):
            raise ValueError(f"interior={self.interior!r}: expected a slope in (0, 1]")

    @property
    def feedforward(self) -> bool:
        return self.shape in ("feedforward", "soft")

    def scale(self, r):
        r = np.asarray(r, dtype=float)
        if self.shape == "soft":
            return np.full_like(r, self.kappa)
        return self.kappa / r if self.shape == "paper" else self.kappa * r

    def psi(self, e):
        """ψ(e) for e in [0, 1) (NumPy)."""
        e = np.asarray(e, dtype=float)
        if self.shape == "paper":
            return 4.0 * np.arctanh(e) / (1.0 - e**2)
        e = np.minimum(e, 1.0)
        if self.shape == "soft":
            return e * (self.interior + (1.0 - self.interior) * e**2)
        return e

    def dpsi_max(self, e_bar):
        """max of ψ' over [0, e_bar] (ψ' is increasing: the paper law's ψ has a positive series)."""
        e = np.asarray(e_bar, dtype=float)
        if self.shape == "paper":
            return 4.0 * (1.0 + 2.0 * e * np.arctanh(e)) / (1.0 - e**2) ** 2
        if self.shape == "soft":
            return self.interior + 3.0 * (1.0 - self.interior) * np.minimum(e, 1.0) ** 2
        return np.ones_like(e)

    def interior_gain(self, r):
        """Small-signal gain d|u_i|/d|x_i - c_i| at the tube's centre, scale(r) ψ'(0) / r, on a tube
        of half-width r: how much of a slow zero-mean push the law cancels while the state is
        inside (paper law 4κ/r², bounded and feedforward κ, soft κ a / r)."""
        r = np.asarray(r, dtype=float)
        return self.scale(r) * self.dpsi_max(np.zeros_like(r)) / r

    def magnitude(self, e, r):
        """|u_i| at |e_i| = e on a tube of half-width r."""
        return self.scale(r) * self.psi(e)

    def describe(self) -> str:
        if self.shape == "paper":
            return f"paper law u = -κ ξ ε, κ = {self.kappa:.4g}"
        if self.shape == "feedforward":
            return f"bounded-gain law with tube feedforward u = ċ - κ r sat(e), κ = {self.kappa:.4g} 1/s"
        if self.shape == "soft":
            return (
                f"soft law u = ċ - κ φ(e), φ(e) = a e + (1-a) e³, a = {self.interior:.3g}, "
                f"κ = {self.kappa:.4g}"
            )
        return f"bounded-gain law u = -κ r sat(e), κ = {self.kappa:.4g} 1/s"


@dataclass(frozen=True)
class STTSettings:
    """What defines an STT controller: the tube variant and the gains of the law."""

    kind: str
    mode: str | None
    kappa: float
    e_max: float
    tube_step: float
    law: str = "paper"
    period: float | None = None
    interior: float = SOFT_INTERIOR
    input_map: str = "identity"


def tube_schedule(t_from, t, t_rest, tube_step):
    """The tube steps that advance z from ``t_from`` to ``t``: (t_to, move, steps, h).

    Fixed steps of h ≤ ``tube_step`` from t_from to t_to = min(t, max(t_from, t_rest)) (z is at
    rest beyond t_rest); ``move`` is t_to > t_from. Elementwise on arrays, so one schedule serves
    one controller (:meth:`STTController.advance`) and a batch of runs (:mod:`stt_sym.sim.batch`).
    """
    t_to = np.minimum(t, np.maximum(t_from, t_rest))
    move = t_to > t_from
    steps = np.where(move, np.ceil((t_to - t_from) / tube_step - 1e-9).astype(int), 0)
    h = np.where(move, (t_to - t_from) / np.maximum(steps, 1), 0.0)
    return t_to, move, steps, h


@dataclass
class STTController:
    """STT controller on a tube: a CasADi ``Function`` u(t, x, z) plus a stateful (t, x) → u.

    ``function`` is the one expression that is simulated, differentiated and exported to C.
    Calling the object as ``controller(t, x)`` advances the tube state z to t (fixed steps of at
    most ``tube_step`` seconds with :attr:`Tube.stepper`, the scheme the generated C code uses;
    nothing to do for closed-form tubes) and returns u: the calling convention every method
    shares in :func:`stt_sym.sim.simulate.simulate` (the method interface of :mod:`stt_sym.study.methods`:
    ``settings``, ``decisions`` — empty, a decision is one evaluation of the law and the simulator
    times those calls — and ``notes()``).

    ``law`` is "paper" (default), "bounded" (:func:`bounded_law`), "feedforward" or "soft"
    (:func:`soft_law`, interior slope ``interior``); ``period`` is
    the control period the law was designed and certified for (None: continuous time).
    :meth:`tick` is the sampled-data call, with the same checks of h as the generated C ``stt_tick``.
    """

    tube: Tube
    kappa: float = 1.0
    e_max: float = 1.0 - 1e-9
    tube_step: float = 0.01
    law: str = "paper"
    period: float | None = None
    interior: float = SOFT_INTERIOR

    @property
    def law_spec(self) -> Law:
        return Law(self.law, self.kappa, self.e_max, self.interior)

    def __post_init__(self):
        self.name = f"STT {self.tube.label}"
        self.reset()

    @cached_property
    def symbols(self):
        n, nz = self.tube.n, self.tube.nz
        t, x, z = ca.SX.sym("t"), ca.SX.sym("x", n), ca.SX.sym("z", nz)
        lo = self.tube.lower_expr(t, z)
        up = self.tube.upper_expr(t, z)
        u, e, viol = self.law_on(t, x, z, lo, up, self.tube.rhs_expr(t, z))
        return t, x, z, u, e, viol, lo, up

    def law_on(self, t, x, z, lo, up, zdot):
        """(u, e, violation) of this law on tube bounds ``lo``, ``up`` given as expressions of (t, z).

        The law's output goes through the plan's model's input map (u = ĝ(x)⁻¹ v under
        ``controller.input_map = "inverse"``, :meth:`stt_sym.task.systems.ControlAffineSystem.map_input`).

        :attr:`symbols` applies it to the tube's own expressions; the exported controller applies
        it to the tube piece by piece (:meth:`stt_sym.tubes.Tube.pieces`), with the same operations.
        """
        cdot = None
        if self.law in ("feedforward", "soft"):  # the centre's velocity along the tube's own flow
            c = 0.5 * (lo + up)
            cdot = ca.jacobian(c, t) + (ca.jtimes(c, z, zdot) if self.tube.nz else 0)
        v, e, viol = law_expr(self.law, x, lo, up, self.kappa, self.e_max, cdot, self.interior)
        system = self.tube.plan.system
        return (v if system is None else system.map_input(x, v)), e, viol

    @cached_property
    def function(self) -> ca.Function:
        """``stt_controller(t, x, z) -> (u, e, violation)``."""
        t, x, z, u, e, viol, _, _ = self.symbols
        return ca.Function(
            "stt_controller", [t, x, z], [u, e, viol], ["t", "x", "z"], ["u", "e", "violation"]
        )

    @cached_property
    def _u_only(self) -> ca.Function:
        t, x, z, u, *_ = self.symbols
        return ca.Function("stt_u", [t, x, z], [u])

    @property
    def settings(self) -> STTSettings:
        return STTSettings(
            self.tube.kind,
            getattr(self.tube, "mode", None),
            self.kappa,
            self.e_max,
            self.tube_step,
            self.law,
            self.period,
            self.interior,
            self.input_map,
        )

    @property
    def input_map(self) -> str:
        """What the law's output goes through: the plan's model's input map (``identity``: u = v)."""
        system = self.tube.plan.system
        return "identity" if system is None else system.input_map

    def notes(self) -> list[str]:
        through = [] if self.input_map == "identity" else ["u = ĝ(x)⁻¹ v through the model's input matrix"]
        if self.period is None:
            return through
        return [f"{self.law_spec.describe()}, designed for a period of {self.period:g} s", *through]

    # --- the worst-case disturbance for this method (stt_sym.task.disturbances.Worst) ----------

    def worst_push(self, t, x):
        """The STT's hardest push: outward from the tube's centre in every dimension (w_i = w̄
        sign(e_i)), the push of the held-loop certificate's own worst case. A tube with a state z
        (the smooth tube) reads z(t) from its own solution on a fine grid (linear between grid
        points; the push stays a corner of the box whatever the interpolation)."""
        lo, up = self.tube_bounds_at(t)
        return x - 0.5 * (lo + up)

    def tube_bounds_at(self, t):
        """(γ_L(t), γ_U(t)) as expressions of t alone (z(t) from :meth:`worst_push`'s grid)."""
        z = self._z_of_t(t) if self.tube.nz else ca.SX(0, 1)
        return self.tube.lower_expr(t, z), self.tube.upper_expr(t, z)

    def worst_key(self) -> tuple:
        return ("stt tube wall", self.tube)

    @cached_property
    def _z_interpolant(self):
        t_end = float(self.tube.plan.t_end)
        ts = np.linspace(0.0, t_end, 4001)
        zs = self.tube.integrate_z(ts)
        return [ca.interpolant(f"z{j}", "linear", [ts], zs[:, j]) for j in range(self.tube.nz)]

    def _z_of_t(self, t):
        return ca.vertcat(*[f(t) for f in self._z_interpolant])

    def reset(self) -> None:
        self.decisions: list = []
        self._t = 0.0
        self._z = np.array(self.tube.z0, dtype=float)

    def advance(self, t: float) -> np.ndarray:
        """Advance the tube state from the last call's time to ``t`` (never backwards).

        A non-finite t leaves z as it is; beyond :attr:`Tube.t_rest` z is at rest, so the steps
        stop there (a call at t = 1e12 costs no more than one at t_rest).
        """
        if not np.isfinite(t):
            return self._z
        t_to, move, steps, h = tube_schedule(self._t, t, self.tube.t_rest, self.tube_step)
        if self.tube.nz and move:
            z, steps, h = self._z, int(steps), float(h)
            for k in range(steps):
                z = self.tube.stepper(self._t + k * h, z, h).full().ravel()
            self._z, self._t = z, float(t_to)
        return self._z

    def __call__(self, t: float, x) -> np.ndarray:
        z = self.advance(float(t))
        return self._u_only(t, np.asarray(x, dtype=float), z).full().ravel()

    def tick_status(self, h: float) -> int:
        """0 when a tick of length h is acceptable, else 2: h not finite, negative, or longer than
        the certified :attr:`period` (by more than rounding). The C ``stt_tick`` applies the same rule.
        """
        if not np.isfinite(h) or h < 0:
            return 2
        if self.period is not None and h > self.period * (1 + 1e-9):
            return 2
        return 0

    def tick(self, t: float, x, h: float) -> tuple[np.ndarray, int]:
        """One sampled-data tick: u at (t, x), status 0/1 (violation) or 2 (h rejected).

        A rejected h still returns the (finite) u at t but does not commit the tick: the next
        call starts from the same tube state, as ``stt_tick`` leaves z unchanged.
        """
        u = self(t, x)
        status = self.tick_status(h)
        if status:
            return u, status
        viol = float(self.function(t, np.asarray(x, dtype=float), self._z)[2])
        return u, int(viol != 0.0)
