"""Control-affine systems ẋ = f(x) + g(x) u + w (paper eq. (sysdyn)).

The controller never sees f or g: they exist here only to *simulate* the plant, to state the
assumption the guarantee needs (Assumption 2: the symmetric part g_s(x) is uniformly positive
definite on the region the tube can visit) and to export the model to python-control and C.

The one exception is chosen by the user: with the input map ``"inverse"``
(:meth:`ControlAffineSystem.with_input_map`, ``[controller] input_map``) the STT law's output v is
applied as u = ĝ(x)⁻¹ v through the nominal model's input matrix ĝ, so the loop the law sees is
ẋ = f + g ĝ⁻¹ v + w: the identity for the nominal model, whatever the robot's heading. The stated
bounds and the region are then those of M = g ĝ⁻¹ (the model declares them: :attr:`inverse_bounds_on`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from stt_sym.errors import SpecError
from stt_sym.ode import rk4_states
from stt_sym.task.spec import INPUT_MAPS, SYSTEM_NAMES

if TYPE_CHECKING:
    from stt_sym.task.spec import Spec

__all__ = [
    "INPUT_MAPS",
    "SYSTEM_NAMES",
    "ControlAffineSystem",
    "ModelBounds",
    "constant_bounds",
    "make_system",
    "rebuild_system",
    "rk4_states",
    "system_for",
]


@dataclass(frozen=True)
class ModelBounds:
    """Stated bounds of g and f over a box of states (what the sampled-data certificate may use).

    Arrays have any leading shape (one entry per box) and a last axis of the state dimension n:
    ``g_diag_lo[..., i] <= g_ii(x) <= g_diag_hi[..., i]``, ``|g_ij(x)| <= g_off[..., i, j]`` for
    j ≠ i (the diagonal of ``g_off`` is 0) and ``|f_i(x)| <= drift[..., i]`` for every x in the box.
    The controller never uses them; only :mod:`stt_sym.verify.sampled` does.
    """

    g_diag_lo: np.ndarray
    g_diag_hi: np.ndarray
    g_off: np.ndarray
    drift: np.ndarray
    #: Under the input map ``"inverse"``: |(ĝ⁻¹)_ij| ≤ ``u_of_v[..., i, j]`` over the box, so the
    #: applied input obeys |u_i| ≤ Σ_j u_of_v_ij |v_j|; None: u = v.
    u_of_v: np.ndarray | None = None


def constant_bounds(
    n: int, g_diag: tuple[float, float], g_offdiag: float = 0.0, drift: float = 0.0
) -> Callable[[np.ndarray, np.ndarray], ModelBounds]:
    """Bounds that hold on the whole state space: g_ii ∈ g_diag, |g_ij| ≤ g_offdiag, |f_i| ≤ drift."""
    off = np.full((n, n), float(g_offdiag))
    np.fill_diagonal(off, 0.0)

    def bounds(lo: np.ndarray, hi: np.ndarray) -> ModelBounds:
        shape = np.shape(lo)
        return ModelBounds(
            np.full(shape, float(g_diag[0])),
            np.full(shape, float(g_diag[1])),
            np.broadcast_to(off, (*shape, n)).copy(),
            np.full(shape, float(drift)),
        )

    return bounds


def held_step_function(
    xdot: Callable, n: int, m: int, w: Callable | None = None, substeps: int = 4, name: str = "plant_step"
) -> ca.Function:
    """``name(t, x, u, h) -> x_next`` for ẋ = xdot(x, u[, w]) with n states and m inputs: RK4
    (``substeps``) from t to t + h with u held and ``w(t, x)`` added (evaluated at every stage)."""
    t, x, u, h = ca.SX.sym("t"), ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("h")
    # The model and w are traced once as Functions and inlined at every RK4 stage (tracing the
    # Python expressions 4·substeps times costs more than the whole step's evaluation).
    xs, us = ca.SX.sym("xs", n), ca.SX.sym("us", m)
    if w is None:
        model = ca.Function("model", [xs, us], [xdot(xs, us)])
        rhs = lambda tt, xx: model(xx, u)  # noqa: E731
    else:
        ws = ca.SX.sym("ws", n)
        model = ca.Function("model", [xs, us, ws], [xdot(xs, us, ws)])
        ts, xw = ca.SX.sym("ts"), ca.SX.sym("xw", n)
        wf = ca.Function("w", [ts, xw], [ca.DM.zeros(n, 1) + w(ts, xw)])
        rhs = lambda tt, xx: model(xx, u, wf(tt, xx))  # noqa: E731
    x_next = rk4_states(rhs, t, x, h, substeps)[-1]
    return ca.Function(name, [t, x, u, h], [x_next], ["t", "x", "u", "h"], ["x_next"])


@dataclass(frozen=True, eq=False)
class ControlAffineSystem:
    """ẋ = f(x) + g(x) u + w with f, g given as CasADi expression builders.

    Two systems are equal when they have the same :attr:`key` (a built-in model: its name, size
    and every declaration applied to it, in order), else only when they are the same object (a
    user's own system, whose functions cannot be compared by value, unless it sets a key). A keyed
    system pickles as its key and is rebuilt from it (process pools, Dask).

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
    bounds_on : callable, optional
        ``bounds_on(lo, hi) -> ModelBounds``: sound bounds of g's entries and of the drift f over
        the boxes [lo, hi] (arrays (..., n)). ``None``: the model states none, and no sampled-data
        certificate can be given for it.
    gain_range : (float, float)
        The declared input-gain uncertainty already folded into ``bounds_on``
        (:meth:`with_gain_range`); (1, 1): none.
    inverse : callable, optional
        ``inverse(x) -> (n, n)``: ĝ(x)⁻¹ of this (nominal) model, finite for every finite x; None:
        the model declares none, and the input map ``"inverse"`` is refused.
    inverse_bounds_on : callable, optional
        ``inverse_bounds_on(lo, hi, s_lo, s_hi, step) -> ModelBounds``: sound bounds of the held
        loop's matrix M(x, x') = g(x) diag(s) ĝ(x')⁻¹ for every pair of states x, x' in the box
        [lo, hi] with |x_l - x'_l| ≤ ``step[..., l]`` (the input is computed at x' = x(t_k) and
        held while the state moves to x = x(t) inside a tick; ``step`` = 0 is the continuous-time
        loop, x = x') and every s with s_lo ≤ s ≤ s_hi (arrays (n,): the plant's per-input gain
        factors); of the drift, and of |ĝ⁻¹| (``u_of_v``). A loop with a :attr:`held_step` may
        state, for a positive step, the bounds of M averaged over [t_k, t_k + s] for every s ≤ h
        instead (its step then bounds a motion that grows at most linearly over the tick): the
        held certificate uses M only through ∫ M (the unicycle, docs/design.md §12).
    inverse_region : (tuple, tuple), optional
        The open box on which M's symmetric part is positive definite (Assumption 2 for the mapped
        loop; default: :attr:`region_lo`, :attr:`region_hi`).
    input_map : {"identity", "inverse"}
        What the STT law's output goes through (:meth:`with_input_map`). With ``"inverse"``,
        :meth:`model_bounds` and the region describe M, and the controller applies ĝ⁻¹.
    input_scale : tuple of float, optional
        The plant's exact per-input factors s (:meth:`with_input_scale`), applied to g; None: 1.
    """

    name: str
    n: int
    f: Callable[[ca.SX], ca.SX]
    g: Callable[[ca.SX], ca.SX]
    region_lo: tuple[float, ...]
    region_hi: tuple[float, ...]
    description: str = ""
    bounds_on: Callable[[np.ndarray, np.ndarray], ModelBounds] | None = None
    gain_range: tuple[float, float] = (1.0, 1.0)
    inverse: Callable[[ca.SX], ca.SX] | None = None
    inverse_bounds_on: Callable[..., ModelBounds] | None = None
    inverse_region: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    input_map: str = "identity"
    input_scale: tuple[float, ...] | None = None
    #: ``held_step(h, w_max, u_abs) -> (..., n)``: the ``step`` handed to :attr:`inverse_bounds_on`
    #: for a held tick of length h under ‖w‖∞ ≤ w_max with the applied input's bound |u| ≤ u_abs
    #: (None: the state's own motion, h (F̄ + w̄ + |g| u_abs), docs/design.md §7). A loop whose M
    #: moves with a coordinate it does not carry states that coordinate's motion here (the
    #: unicycle's heading, :mod:`stt_sym.task.robots`).
    held_step: Callable | None = None
    #: A value that identifies the model (None: the object itself does). It speaks for the
    #: system only as this module's builders made it (:func:`make_system` and the ``with_*``
    #: methods seal it): a copy made any other way (``dataclasses.replace``) compares by identity.
    key: tuple | None = None

    @property
    def valued(self) -> bool:
        """Whether the system compares, hashes and pickles by its :attr:`key`."""
        return self.key is not None and self.__dict__.get("_sealed", False)

    def __eq__(self, other) -> bool:
        if self is other:
            return True
        if not isinstance(other, ControlAffineSystem) or not (self.valued and other.valued):
            return False
        return self.key == other.key

    def __hash__(self) -> int:
        return hash(self.key) if self.valued else id(self)

    def __reduce__(self):
        if not self.valued:  # a user's own system pickles field by field (its functions must)
            return (_from_fields, (type(self), {f: getattr(self, f) for f in self.__dataclass_fields__}))
        return (rebuild_system, (self.key,))

    def _keyed(self, *step) -> tuple | None:
        """The key of this system with one more declaration ``step`` (None unless it is valued)."""
        return (*self.key, step) if self.valued else None

    def model_bounds(self, lo, hi, step=None) -> ModelBounds | None:
        """The stated bounds of the loop the STT law drives, over the boxes [lo, hi] (shape (..., n)):
        of g itself (input map ``identity``, :meth:`input_bounds`) or of M = g diag(s) ĝ⁻¹ over the
        declared gain range and the plant's factors (``inverse``); None if none are stated.

        ``step`` (shape (..., n), default 0) bounds how far the state moves inside one held tick,
        |x_l(t) - x_l(t_k)| ≤ step_l. Under the identity map the held input u_k meets g at the
        current state x(t) only, so g's bounds over the box already hold and ``step`` changes
        nothing; under ``inverse`` the input was mapped through ĝ(x(t_k))⁻¹ and the plant applies
        g(x(t)), so M is bounded over every such pair of states (:attr:`inverse_bounds_on`)."""
        if self.input_map == "identity":
            return self.input_bounds(lo, hi)
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        step = np.zeros(np.broadcast_shapes(lo.shape, hi.shape)) if step is None else np.asarray(step, float)
        scale = np.ones(self.n) if self.input_scale is None else np.asarray(self.input_scale, dtype=float)
        lo_s, hi_s = self.gain_range
        return self.inverse_bounds_on(lo, hi, lo_s * scale, hi_s * scale, step)

    def input_bounds(self, lo, hi) -> ModelBounds | None:
        """The stated bounds of g and f themselves over the boxes [lo, hi], whatever the input map
        (an error Δu in the applied input moves ẋ by g Δu); None if none are stated."""
        if self.bounds_on is None:
            return None
        return self.bounds_on(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))

    def with_bounds(
        self, bounds_on: Callable[[np.ndarray, np.ndarray], ModelBounds], *, declared: tuple | None = None
    ) -> ControlAffineSystem:
        """A copy of this system with other stated bounds (e.g. a task's ``[system]`` declarations).

        ``declared``: the values the bounds were made from (:func:`constant_bounds`' arguments),
        which keep the copy comparable by value; without them it is equal only to itself.
        Bounds stated for g say nothing of g ĝ⁻¹, so the model's bounds of its input map are dropped
        (the input map ``"inverse"`` is then refused)."""
        if self.input_map != "identity":
            raise SpecError(
                "system: stated bounds of g cannot be combined with controller.input_map='inverse' "
                "(they do not bound g ĝ⁻¹); remove one of them"
            )
        key = None if declared is None else self._keyed("bounds", tuple(declared))
        return _sealed(replace(self, bounds_on=bounds_on, inverse_bounds_on=None, key=key))

    def with_input_map(self, input_map: str) -> ControlAffineSystem:
        """This model with the STT law's output applied through ``input_map`` (:data:`INPUT_MAPS`).

        ``"inverse"``: u = ĝ(x)⁻¹ v. The law stays free of f and of the plant's deviation from the
        model, but it uses the model's input matrix; the certificate then holds for the mapped loop
        ẋ = f + g ĝ⁻¹ v + w over the declared gain range. Refused (:class:`SpecError`) for a model
        that declares no inverse with bounds, or whose bounds were replaced by a task's."""
        if input_map not in INPUT_MAPS:
            raise SpecError(f"controller.input_map={input_map!r}: expected one of {', '.join(INPUT_MAPS)}")
        if input_map == self.input_map:
            return self
        if input_map == "inverse" and (self.inverse is None or self.inverse_bounds_on is None):
            why = "declares no inverse input map" if self.inverse is None else "has task-stated bounds of g"
            raise SpecError(
                f"controller.input_map='inverse': model {self.name!r} {why}; use input_map='identity'"
            )
        return _sealed(replace(self, input_map=input_map, key=self._keyed("input_map", input_map)))

    @property
    def region(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(lo, hi) of the open box on which the loop the law drives meets Assumption 2: the
        model's region, or under the input map ``"inverse"`` the region of M = g ĝ⁻¹."""
        if self.input_map == "inverse" and self.inverse_region is not None:
            return tuple(self.inverse_region[0]), tuple(self.inverse_region[1])
        return tuple(self.region_lo), tuple(self.region_hi)

    def map_input(self, x, v):
        """The applied input for the law's output v at state x (expressions): v itself, or
        ĝ(x)⁻¹ v with x's non-finite entries read as 0 (the law flags such a state; u stays finite)."""
        if self.input_map == "identity":
            return v
        finite = float(np.finfo(float).max)
        x_safe = ca.if_else(ca.fabs(x) <= finite, x, 0.0)  # false for NaN
        u = ca.mtimes(self.inverse(x_safe), v)
        return ca.fmin(ca.fmax(u, -finite), finite)

    def with_gain_range(self, lo: float, hi: float) -> ControlAffineSystem:
        """This model with its input gain declared uncertain: the plant's g is this g times a factor
        in [lo, hi] per input (g(x) diag(s), s_j ∈ [lo, hi]).

        The stated bounds become g_ii ∈ [lo g_ii,lo, hi g_ii,hi] and |g_ij| ≤ hi ḡ_ij, so every
        certificate that uses them (:mod:`stt_sym.verify.sampled`) holds for every plant in the
        range; f, g themselves (the nominal model the baselines use) are unchanged. A model without
        stated bounds stays without. Assumption 2 (g_s positive definite) is kept by any positive
        diagonal scaling of a diagonally dominant g, which is what the built-in models have.
        """
        lo, hi = float(lo), float(hi)
        key = self._keyed("gain_range", (lo, hi))
        if (lo, hi) == (1.0, 1.0) or self.bounds_on is None:
            return _sealed(replace(self, gain_range=(lo, hi), key=key))
        inner = self.bounds_on

        def bounds(box_lo: np.ndarray, box_hi: np.ndarray) -> ModelBounds:
            mb = inner(box_lo, box_hi)
            return ModelBounds(mb.g_diag_lo * lo, mb.g_diag_hi * hi, mb.g_off * hi, mb.drift)

        return _sealed(replace(self, bounds_on=bounds, gain_range=(lo, hi), key=key))

    def with_input_scale(self, factors) -> ControlAffineSystem:
        """The plant g(x) diag(s): each input's effect scaled by s_j > 0 (an actuator stronger or
        weaker than the model). Stated bounds scale likewise; f is unchanged."""
        s = np.broadcast_to(np.asarray(factors, dtype=float), (self.n,)).copy()
        if not np.all(np.isfinite(s) & (s > 0)):
            raise SpecError(f"input scale={s.tolist()}: expected finite factors > 0")
        g0, S = self.g, ca.DM(np.diag(s))
        prior = np.ones(self.n) if self.input_scale is None else np.asarray(self.input_scale, dtype=float)
        scaled = replace(
            self,
            g=lambda x: ca.mtimes(g0(x), S),
            name=f"{self.name}×{'/'.join(f'{v:g}' for v in s)}",
            input_scale=tuple((prior * s).tolist()),
            key=self._keyed("input_scale", tuple(s.tolist())),
        )
        if self.bounds_on is None:
            return _sealed(scaled)
        inner = self.bounds_on

        def bounds(lo: np.ndarray, hi: np.ndarray) -> ModelBounds:
            mb = inner(lo, hi)
            return ModelBounds(mb.g_diag_lo * s, mb.g_diag_hi * s, mb.g_off * s[None, :], mb.drift)

        return _sealed(replace(scaled, bounds_on=bounds))

    def xdot(self, x, u, w=None):
        """The one place the dynamics are written: f(x) + g(x) u + w."""
        out = self.f(x) + ca.mtimes(self.g(x), u)
        return out if w is None else out + w

    @property
    def dynamics(self) -> ca.Function:
        """CasADi Function ``xdot(x, u, w)``."""
        x, u, w = (ca.SX.sym(s, self.n) for s in "xuw")
        return ca.Function(
            f"{self.identifier}_xdot", [x, u, w], [self.xdot(x, u, w)], ["x", "u", "w"], ["xdot"]
        )

    @property
    def identifier(self) -> str:
        """The model's name as an identifier (CasADi and python-control names): a name may hold
        '-', '×', '/' or '.' (van-der-pol, a scaled plant), which become '_'."""
        name = "".join(c if c.isascii() and (c.isalnum() or c == "_") else "_" for c in self.name)
        return name if name and name[0].isalpha() else f"m_{name}"

    def step_function(
        self, w: Callable | None = None, substeps: int = 4, name: str = "plant_step"
    ) -> ca.Function:
        """``name(t, x, u, h) -> x_next``: RK4 (``substeps``) from t to t + h with u held and w added.

        ``w(t, x)`` builds the disturbance's expression (it may depend on the state: a feedback
        disturbance is evaluated at every RK4 stage).
        """
        return held_step_function(self.xdot, self.n, self.n, w, substeps, name)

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
        region_lo, region_hi = self.region
        for label, box in (("initial", spec.initial), ("target", spec.target)):
            for i in range(self.n):
                lo, hi = region_lo[i], region_hi[i]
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
            name=self.identifier,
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
        _omni_bounds,
        inverse=lambda x: g(x).T,  # R(x3)ᵀ ⊕ 1: the world-frame command in the robot's frame
        inverse_bounds_on=_omni_inverse_bounds,
        inverse_region=((-np.inf,) * 3, (np.inf,) * 3),
    )


def _abs_trig_max(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(max |cos|, max |sin|) over each interval [a, b] (1 where it holds a peak or is unbounded)."""
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(a) & np.isfinite(b)
        a0, b0 = np.where(finite, a, 0.0), np.where(finite, b, 0.0)
        ends_cos = np.maximum(np.abs(np.cos(a0)), np.abs(np.cos(b0)))
        ends_sin = np.maximum(np.abs(np.sin(a0)), np.abs(np.sin(b0)))
        # |cos| peaks at kπ, |sin| at π/2 + kπ: is one of them inside [a, b]?
        cos_peak = np.floor(b0 / np.pi) >= np.ceil(a0 / np.pi)
        sin_peak = np.floor((b0 - np.pi / 2) / np.pi) >= np.ceil((a0 - np.pi / 2) / np.pi)
    cos_max = np.where(finite & ~cos_peak, ends_cos, 1.0)
    sin_max = np.where(finite & ~sin_peak, ends_sin, 1.0)
    return cos_max, sin_max


def _omni_inverse_bounds(
    lo: np.ndarray, hi: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray, step: np.ndarray
) -> ModelBounds:
    """M = R(x3) diag(s1, s2) R(x3')ᵀ ⊕ s3 for u = (R(x3')ᵀ ⊕ 1) v computed at heading x3' and
    applied while the plant g diag(s) is at heading x3, with |x3 - x3'| ≤ Δ = step₃.

    Write M's planar block as N R(δ), N = R(x3) diag(s1, s2) R(x3)ᵀ (symmetric; N11 and N22 lie
    between s1 and s2, |N12| = |s1 - s2| |sin 2x3| / 2) and δ = x3 - x3' (rotations commute). Then
    M11 = N11 cos δ + N12 sin δ and M12 = -N11 sin δ + N12 cos δ (M22, M21 alike): with
    cos δ ≥ cos Δ and |sin δ| ≤ sin min(Δ, π/2),

        M11, M22 ≥ min(s_min cos Δ, s_max cos Δ) - |N12|max sin Δ,   ≤ s_max + |N12|max sin Δ,
        |M12|, |M21| ≤ s_max sin Δ + |N12|max.

    At Δ = 0 (the continuous-time loop) this is the decoupled M = N: for s1 = s2 the identity
    times s. The applied input is |u| ≤ |R(x3')|ᵀ |v| entrywise, with |cos|, |sin| bounded over
    the heading interval."""
    shape = lo.shape[:-1]
    d_lo = np.array([min(s_lo[0], s_lo[1]), min(s_lo[0], s_lo[1]), s_lo[2]], dtype=float)
    d_hi = np.array([max(s_hi[0], s_hi[1]), max(s_hi[0], s_hi[1]), s_hi[2]], dtype=float)
    spread = 0.5 * max(s_hi[0] - s_lo[1], s_hi[1] - s_lo[0], 0.0)
    _, sin2_max = _abs_trig_max(2.0 * lo[..., 2], 2.0 * hi[..., 2])
    n12 = spread * sin2_max
    with np.errstate(invalid="ignore"):  # an unbounded heading box: the turn is the step's
        turn = np.minimum(np.broadcast_to(step[..., 2], shape), hi[..., 2] - lo[..., 2])
    turn = np.where(np.isnan(turn), np.inf, np.maximum(turn, 0.0))
    cos_t = np.where(turn < np.pi, np.cos(np.minimum(turn, np.pi)), -1.0)
    sin_t = np.sin(np.minimum(turn, np.pi / 2))
    g_lo = np.broadcast_to(d_lo, (*shape, 3)).copy()
    g_hi = np.broadcast_to(d_hi, (*shape, 3)).copy()
    planar_lo = np.minimum(d_lo[0] * cos_t, d_hi[0] * cos_t) - n12 * sin_t
    g_lo[..., 0] = g_lo[..., 1] = planar_lo
    g_hi[..., 0] = g_hi[..., 1] = d_hi[0] + n12 * sin_t
    off = np.zeros((*shape, 3, 3))
    off[..., 0, 1] = off[..., 1, 0] = d_hi[0] * sin_t + n12
    cos_max, sin_max = _abs_trig_max(lo[..., 2], hi[..., 2])
    u_of_v = np.zeros((*shape, 3, 3))
    u_of_v[..., 0, 0] = u_of_v[..., 1, 1] = cos_max
    u_of_v[..., 0, 1] = u_of_v[..., 1, 0] = sin_max
    u_of_v[..., 2, 2] = 1.0
    return ModelBounds(g_lo, g_hi, off, np.zeros((*shape, 3)), u_of_v)


def _diagonal_inverse_bounds(inv_abs_max: float, drift=None, gain_change=None):
    """Bounds of M = g(x) diag(s) ĝ(x')⁻¹ for a diagonal g (diagonal matrices commute):
    M_ii = s_i g_ii(x) / g_ii(x'), with |ĝ⁻¹_ii| ≤ ``inv_abs_max`` (so g_ii ≥ 1/inv_abs_max), the
    drift bound ``drift(lo, hi)`` (None: no drift) and ``gain_change(lo, hi, step)``, a bound of
    |g_ii(x) - g_ii(x')| for states a step apart (None: g is constant). The ratio is then within
    1 ± gain_change · inv_abs_max of 1: M_ii = diag(s) exactly where g does not change."""

    def bounds(lo: np.ndarray, hi: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray, step: np.ndarray):
        shape, n = lo.shape[:-1], lo.shape[-1]
        rel = np.zeros((*shape, n)) if gain_change is None else gain_change(lo, hi, step) * inv_abs_max
        return ModelBounds(
            np.asarray(s_lo, dtype=float) * (1.0 - rel),
            np.asarray(s_hi, dtype=float) * (1.0 + rel),
            np.zeros((*shape, n, n)),
            np.zeros((*shape, n)) if drift is None else drift(lo, hi),
            np.broadcast_to(inv_abs_max * np.eye(n), (*shape, n, n)).copy(),
        )

    return bounds


def _omni_bounds(lo: np.ndarray, hi: np.ndarray) -> ModelBounds:
    """g = R(x3) ⊕ 1 over x3 ∈ [lo3, hi3]: g11 = g22 = cos x3, |g12| = |g21| = |sin x3|, no drift.

    cos is concave on [-π/2, π/2], so its minimum over an interval is at an end and its maximum is
    1 when the interval contains 0; |sin| is largest at the end farther from 0. Outside that range
    the lower bound is taken as min(cos) over the interval clipped to [-π, π] (≤ 0: no certificate).
    """
    a, b = lo[..., 2], hi[..., 2]
    inside = (a > -np.pi / 2) & (b < np.pi / 2)
    with np.errstate(invalid="ignore"):  # unbounded boxes: cos(±inf) is NaN, masked below
        cos_a, cos_b, sin_a, sin_b = np.cos(a), np.cos(b), np.abs(np.sin(a)), np.abs(np.sin(b))
    cos_lo = np.where(inside, np.minimum(cos_a, cos_b), -1.0)
    cos_hi = np.where(~inside, 1.0, np.where((a <= 0) & (b >= 0), 1.0, np.maximum(cos_a, cos_b)))
    sin_max = np.where(inside, np.maximum(sin_a, sin_b), 1.0)
    ones = np.ones_like(a)
    g_lo = np.stack([cos_lo, cos_lo, ones], axis=-1)
    g_hi = np.stack([cos_hi, cos_hi, ones], axis=-1)
    off = np.zeros((*a.shape, 3, 3))
    off[..., 0, 1] = off[..., 1, 0] = sin_max
    return ModelBounds(g_lo, g_hi, off, np.zeros_like(g_lo))


def _integrator(n: int) -> ControlAffineSystem:
    return ControlAffineSystem(
        "integrator",
        n,
        lambda x: 0 * x,
        lambda x: ca.DM.eye(n),
        (-np.inf,) * n,
        (np.inf,) * n,
        f"{n}-D single integrator ẋ = u + w",
        constant_bounds(n, (1.0, 1.0)),
        inverse=lambda x: ca.DM.eye(n),
        inverse_bounds_on=_diagonal_inverse_bounds(1.0),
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
        # g_ii = 1 + 0.5 sin² x_i ∈ [1, 1.5]; |g_ij| = 0.4 off the diagonal; no drift.
        constant_bounds(n, (1.0, 1.5), 0.4),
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
        _van_der_pol_bounds,
        inverse=lambda x: ca.diag(1.0 / ca.diag(g(x))),  # g_ii ≥ 0.7: finite everywhere
        inverse_bounds_on=_diagonal_inverse_bounds(
            1.0 / 0.7,
            lambda lo, hi: _van_der_pol_bounds(lo, hi).drift,
            # g11 = 1 + 0.3 cos x1, g22 = 1 + 0.3 sin x2: |Δg_ii| ≤ 0.3 |Δx_i| and ≤ 0.6
            lambda lo, hi, step: np.minimum(0.3 * step, 0.6),
        ),
    )


def _van_der_pol_bounds(lo: np.ndarray, hi: np.ndarray) -> ModelBounds:
    """Interval bounds over the box: |f1| = |x2|, |f2| ≤ max|1 - x1²| max|x2| + max|x1|; g_ii ∈ [0.7, 1.3].

    The drift is state-dependent and unbounded on R², so it is bounded over each box the tube
    visits (interval arithmetic on f's expression: sound, not tight).
    """
    ax1 = np.maximum(np.abs(lo[..., 0]), np.abs(hi[..., 0]))
    ax2 = np.maximum(np.abs(lo[..., 1]), np.abs(hi[..., 1]))
    spans_0 = (lo[..., 0] <= 0) & (hi[..., 0] >= 0)
    x1sq_lo = np.where(spans_0, 0.0, np.minimum(lo[..., 0] ** 2, hi[..., 0] ** 2))
    one_minus = np.maximum(np.abs(1 - x1sq_lo), np.abs(1 - ax1**2))
    drift = np.stack([ax2, one_minus * ax2 + ax1], axis=-1)
    shape = drift.shape
    return ModelBounds(np.full(shape, 0.7), np.full(shape, 1.3), np.zeros((*shape, 2)), drift)


_BUILDERS = {
    "omni": _omni,
    "integrator": _integrator,
    "skewed-integrator": _skewed_integrator,
    "van-der-pol": _van_der_pol,
}
if tuple(_BUILDERS) != SYSTEM_NAMES:  # pragma: no cover - the spec validates exactly these names
    raise ImportError("stt_sym.task.spec.SYSTEM_NAMES and the built-in models differ")


def make_system(name: str, n: int) -> ControlAffineSystem:
    """Built-in system ``name`` with ``n`` states."""
    if name not in _BUILDERS:
        raise SpecError(f"system.model={name!r}: expected one of {', '.join(SYSTEM_NAMES)}")
    return _sealed(replace(_BUILDERS[name](n), key=(name, int(n))))


def rebuild_system(key: tuple) -> ControlAffineSystem:
    """The built-in system with this :attr:`~ControlAffineSystem.key`: the model, then each
    declaration in order (how a keyed system is unpickled)."""
    name, n, *steps = key
    system = make_system(name, n)
    for what, value in steps:
        if what == "bounds":
            g_lo, g_hi, g_off, drift = value
            system = system.with_bounds(constant_bounds(n, (g_lo, g_hi), g_off, drift), declared=value)
        elif what == "gain_range":
            system = system.with_gain_range(*value)
        elif what == "input_map":
            system = system.with_input_map(value)
        elif what == "input_scale":
            system = system.with_input_scale(value)
        else:  # pragma: no cover - keys are made by the methods above only
            raise ValueError(f"system key: unknown declaration {what!r}")
    return system


def _from_fields(cls, fields: dict):
    return cls(**fields)


def _sealed(system: ControlAffineSystem) -> ControlAffineSystem:
    """Mark a system made by this module's builders: its key speaks for it (only when it has one)."""
    if system.key is not None:
        object.__setattr__(system, "_sealed", True)
    return system


def system_for(spec: Spec) -> ControlAffineSystem:
    """The built-in system a task is posed for, with the task's ``[system]`` declared bounds if any
    and its ``controller.input_map``.

    Called where a task is made (:func:`stt_sym.task.task.as_task`) and nowhere else: every
    stage takes the task's system object, so a user's own :class:`ControlAffineSystem` flows the
    same way. Two calls on equal specs give equal systems (by :attr:`~ControlAffineSystem.key`).
    """
    system = make_system(spec.system.model, spec.n)
    declared = spec.system.declared_bounds()
    if declared is not None:
        g_lo, g_hi, g_off, drift = declared
        system = system.with_bounds(constant_bounds(spec.n, (g_lo, g_hi), g_off, drift), declared=declared)
    if spec.system.gain_range != (1.0, 1.0):
        system = system.with_gain_range(*spec.system.gain_range)
    return system.with_input_map(spec.controller.input_map)
