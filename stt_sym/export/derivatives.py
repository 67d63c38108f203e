"""Derivative checks: CasADi AD against central finite differences and hand-derived closed forms.

Checked on random points of a synthesised controller (t ∈ [0, 1.1 t_c], x inside the tube with
|e_i| ≤ 0.9, z on the tube's trajectory):

* ρ̇ (AD) against the paper's formula ρ̇ = t_c (T̂lo - Ŝlo) / (t_c - t)² sech²(t / (t_c - t));
* ∂u/∂x (AD) against central differences, and against the closed form of the law, which is
  diagonal with ∂u_i/∂x_i = -16 κ (1 + e_i ε_i) / (γ_d,i² (1 - e_i²)²);
* ∂u/∂t (AD, along the tube's flow) against central differences in t (z advanced by ż);
* dγ/dt (AD) against central differences of γ(t, z(t)).

A check passes when |AD - reference| ≤ rtol |reference| + atol everywhere. Finite differences are
central with h = 1e-5 (the features of γ and u in t and x are ≥ 1e-2 wide), Richardson-
extrapolated over h and h/2: truncation O(h⁴),
rounding O(ε |f| / h) ≈ 2e-11 |f|; so rtol = 1e-6, and atol = 1e-8 times the largest |AD| value
of that quantity (for entries that are zero up to rounding). Closed forms are exact up to
rounding: rtol = 1e-9, atol = 1e-12 times the largest |AD| value (near t_c the factor
(t_c - t)⁻² of ρ̇ amplifies rounding).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from stt_sym.synthesis.pipeline import Synthesis
from stt_sym.task import geometry as geo

__all__ = ["DerivativeCheck", "DerivativeReport", "check_derivatives", "law_diagonal_closed_form"]

FD_TOL = (1e-6, 1e-8)
EXACT_TOL = (1e-9, 1e-12)
_H = 1e-5


@dataclass(frozen=True)
class DerivativeCheck:
    """One comparison; ``worst`` is max |err| / (rtol |ref| + atol): the check passes when ≤ 1."""

    name: str
    reference: str
    max_abs_error: float
    max_rel_error: float
    worst: float
    where: str
    rtol: float
    atol: float

    @property
    def passed(self) -> bool:
        return bool(np.isfinite(self.worst) and self.worst <= 1.0)

    def line(self) -> str:
        mark = "ok  " if self.passed else "FAIL"
        return (
            f"{mark} {self.name:<10s} vs {self.reference:<23s} max abs {self.max_abs_error:8.2e}  "
            f"max rel {self.max_rel_error:8.2e}  ({self.worst:.2g} of tolerance rtol {self.rtol:.0e}"
            f" + atol {self.atol:.1e})  worst at {self.where}"
        )

    def to_dict(self) -> dict:
        return {**self.__dict__, "passed": self.passed}


@dataclass(frozen=True)
class DerivativeReport:
    tube: str
    points: int
    checks: tuple[DerivativeCheck, ...]

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def summary(self) -> str:
        head = (
            f"derivatives of {self.tube} on {self.points} random points: {'PASS' if self.passed else 'FAIL'}"
        )
        return "\n".join([head] + ["  " + c.line() for c in self.checks])


def law_diagonal_closed_form(x, gamma_l, gamma_u, kappa: float) -> np.ndarray:
    """Hand-derived ∂u_i/∂x_i of u = -κ ξ ε (arrays (N, n)); the off-diagonal terms are zero."""
    gd = gamma_u - gamma_l
    e = (2 * x - (gamma_u + gamma_l)) / gd
    eps = np.log((1 + e) / (1 - e))
    return -16.0 * kappa * (1 + e * eps) / (gd**2 * (1 - e**2) ** 2)


def _compare(name, reference, ad, ref, where_labels, tol) -> DerivativeCheck:
    ad, ref = np.asarray(ad, float), np.asarray(ref, float)
    rtol, atol_rel = tol
    atol = atol_rel * max(float(np.abs(ad).max()), 1e-300)
    err = np.abs(ad - ref)
    norm = err / (rtol * np.abs(ref) + atol)
    k = np.unravel_index(int(np.argmax(norm)), norm.shape)
    big = np.abs(ref) > atol / rtol
    rel = float((err[big] / np.abs(ref[big])).max()) if big.any() else 0.0
    return DerivativeCheck(
        name, reference, float(err.max()), rel, float(norm.max()), where_labels[k[0]], rtol, atol
    )


def _central(fun, h: float):
    """Richardson-extrapolated central difference of fun(s) at s = 0 (fun returns an array)."""
    c1 = (fun(h) - fun(-h)) / (2 * h)
    c2 = (fun(h / 2) - fun(-h / 2)) / h
    return (4 * c2 - c1) / 3


def check_derivatives(
    syn: Synthesis, *, points: int = 200, seed: int = 0, law_diagonal: Callable = law_diagonal_closed_form
) -> DerivativeReport:
    """Run every check on ``points`` random points; ``law_diagonal`` is the hand formula to test."""
    spec, tube, ctrl = syn.spec, syn.tube, syn.controller
    n, nz, t_c = spec.n, tube.nz, spec.t_c
    rng = np.random.default_rng(seed)
    ts = np.sort(rng.uniform(0, spec.t_end, points))  # over the run: horizon × t_c
    zs = tube.integrate_z(np.concatenate([[0.0], ts]))[1:]
    lo, up = (np.asarray(a.full()).T for a in tube.bounds.map(points)(ts[None, :], zs.T))
    xs = 0.5 * (lo + up) + 0.5 * (up - lo) * rng.uniform(-0.9, 0.9, size=(points, n))
    labels = [f"t={t:.3f}" for t in ts]

    t, x, z, u, *_ = ctrl.symbols
    du_dt_expr = ca.jacobian(u, t) + (ca.jtimes(u, z, tube.rhs_expr(t, z)) if nz else 0)
    jac = ca.Function("law_jacobians", [t, x, z], [ca.jacobian(u, x), du_dt_expr])
    uf, gf, der = ctrl._u_only, tube.bounds, tube.derivatives

    tt = ca.SX.sym("t")
    d_rho = ca.Function("d_rho", [tt], [ca.jacobian(ca.vertcat(*syn.plan.rho(tt, geo.CASADI)), tt)])
    ad_rho = np.asarray(d_rho.map(points)(ts[None, :])).T
    paper = np.stack(
        [geo.rho_dot_paper(ts, syn.plan.s_lo[i], syn.plan.t_lo[i], t_c) for i in range(n)], axis=1
    )

    J, fd_x = np.zeros((points, n, n)), np.zeros((points, n, n))
    Jt, fd_t = np.zeros((points, n)), np.zeros((points, n))
    dg_ad, dg_fd = np.zeros((points, n)), np.zeros((points, n))
    for k in range(points):
        tk, xk, zk = ts[k], xs[k], zs[k]
        a, b = jac(tk, xk, zk)
        J[k], Jt[k] = np.asarray(a), np.asarray(b).ravel()
        for j in range(n):
            ej = np.eye(n)[j]
            fd_x[k, :, j] = _central(
                lambda s, t=tk, x=xk, z=zk, ej=ej: np.asarray(uf(t, x + s * ej, z)).ravel(), _H
            )
        zd = np.asarray(tube.rhs(tk, zk)).ravel()
        # z moved along its flow to first order: the O(s²) terms are even in s and cancel.
        fd_t[k] = _central(lambda s, t=tk, x=xk, z=zk, v=zd: np.asarray(uf(t + s, x, z + s * v)).ravel(), _H)
        dg_ad[k] = np.asarray(der(tk, zk)[1]).ravel()
        dg_fd[k] = _central(lambda s, t=tk, z=zk, v=zd: np.asarray(gf(t + s, z + s * v)[0]).ravel(), _H)
    hand = np.zeros_like(J)
    idx = np.arange(n)
    hand[:, idx, idx] = law_diagonal(xs, lo, up, ctrl.kappa)
    checks = (
        _compare("rho_dot", "paper's formula", ad_rho, paper, labels, EXACT_TOL),
        _compare("du/dx", "central differences", J, fd_x, labels, FD_TOL),
        _compare("du/dx", "closed form (diagonal)", J, hand, labels, EXACT_TOL),
        _compare("du/dt", "central differences", Jt, fd_t, labels, FD_TOL),
        _compare("dgamma/dt", "central differences", dg_ad, dg_fd, labels, FD_TOL),
    )
    return DerivativeReport(tube.label, points, checks)
