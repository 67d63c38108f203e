"""Tube variants: Theorem 1 / Lemma 1 on built tubes, the paper mode's measured defects,
smoothness per variant, and a certifier that a coarse grid cannot fool."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from stt_sym import Box, Spec, certify, plan_for
from stt_sym.synthesis.routes import build_tube
from stt_sym.task.spec import SystemSettings, TubeSettings, builtin_spec_path, spec_from_dict

TS = np.linspace(0.0, 80.0, 8001)


@pytest.fixture(scope="module")
def samples(safe_plan):
    variants = {
        "closed-form": ("closed-form", None),
        "guarded": ("smooth", "guarded"),
        "paper": ("smooth", "paper"),
        "circumvent": ("circumvent", None),
    }
    return {k: build_tube(safe_plan, kind, mode=mode).sample(TS) for k, (kind, mode) in variants.items()}


def test_every_variant_has_the_same_interface(safe_plan):
    for kind, mode in (
        ("closed-form", None),
        ("circumvent", None),
        ("smooth", "guarded"),
        ("smooth", "paper"),
    ):
        tube = build_tube(safe_plan, kind, mode=mode)
        lo, up = tube.bounds(0.0, tube.z0)
        assert np.allclose(np.array(up - lo).ravel(), safe_plan.width)
        assert tube.rhs(0.0, tube.z0).shape == (tube.nz, 1)
    assert build_tube(safe_plan, "closed-form").nz == 0
    assert build_tube(safe_plan, "smooth").nz == len(safe_plan.bent_dims())


def test_guarded_ode_reproduces_the_closed_form_tube(samples):
    # Guarded φ terms track the same references with error decaying like (t_end - t)²; what is
    # left is the integrator's tolerance (rtol 1e-10, atol 1e-12) accumulated over 80 s.
    dev = np.abs(samples["guarded"].lower - samples["closed-form"].lower).max()
    assert dev < 1e-6


def test_paper_mode_drifts_and_misses_the_target(safe_plan, samples):
    """Documented behaviour (paper/NOTES.md): the literal ODE does not return to ρ after a detour."""
    lo_tc = samples["paper"].lower[-1]
    drift = lo_tc - np.array(safe_plan.t_lo)
    assert abs(drift[0]) < 1e-9 and abs(drift[2]) < 1e-9  # unbent dimensions follow ρ exactly
    assert 0.2 < drift[1] < 0.4  # measured 0.288 in x2 (the bent dimension)
    cert = certify(build_tube(safe_plan, "smooth", mode="paper"))
    assert not cert.condition("(ii)").holds
    assert cert.condition("(ii)").margin == pytest.approx(0.025 - drift[1], abs=1e-3)


def test_paper_mode_alpha1_starts_at_one_half(safe_plan):
    """Defect (a): α1(0) = 0.5 per detour, so γ̇_L,k(0) = ρ̇_k(0)/2^m (m detours in x_k), not ρ̇_k(0)."""
    paper = build_tube(safe_plan, "smooth", mode="paper")
    guarded = build_tube(safe_plan, "smooth", mode="guarded")
    rate_paper = float(paper.rhs(0.0, paper.z0)[0])
    rate_guarded = float(guarded.rhs(0.0, guarded.z0)[0])
    m = sum(d.dim == paper._dims[0] for d in safe_plan.detours)
    assert m == 2
    assert rate_paper == pytest.approx(0.5**m * rate_guarded, rel=1e-9)


def test_smoothness_circumvent_is_far_worse(samples):
    d = {k: np.abs(s.dlower).max() for k, s in samples.items()}
    dd = {k: np.abs(s.ddlower).max() for k, s in samples.items()}
    assert d["circumvent"] > 5 * d["closed-form"]
    assert dd["circumvent"] > 30 * dd["closed-form"]
    assert dd["guarded"] == pytest.approx(dd["closed-form"], rel=1e-3)


def test_theorem_1_conditions_on_every_sound_variant(safe_plan, samples, paper_spec):
    for key in ("closed-form", "guarded", "circumvent"):
        s = samples[key]
        assert np.all(s.lower[0] >= paper_spec.initial.lo_array) and np.all(
            s.upper[0] <= paper_spec.initial.hi_array
        )
        assert np.all(s.lower[-1] >= paper_spec.target.lo_array - 1e-9)
        assert np.all(s.upper[-1] <= paper_spec.target.hi_array + 1e-9)
        assert np.all(s.upper > s.lower)
        assert np.all(np.isfinite(s.ddlower))


def _thin_obstacle_spec(thickness):
    """Integrator task whose tube sweeps past a thin obstacle in a small fraction of a second."""
    return Spec(
        t_c=10.0,
        initial=Box([0, 0], [1, 1], name="initial"),
        target=Box([20, 0], [21, 1], name="target"),
        unsafe=(Box([10, 0.2], [10 + thickness, 0.3], name="U1"),),
        system=SystemSettings("integrator"),
        tube=TubeSettings(kind="closed-form", rule="paper", delta=1.0, delta_t=0.2, v=0.05),
    )


def test_certify_is_not_fooled_by_a_coarse_grid():
    spec = _thin_obstacle_spec(1e-3)
    plan = plan_for(spec)
    # Disable the detour so the tube goes straight through the obstacle.
    from dataclasses import replace

    straight = replace(plan, detours=())
    tube = build_tube(straight, "closed-form")
    coarse = tube.sample(np.linspace(0, 10, 11))
    from stt_sym.task.geometry import signed_gap

    u = spec.unsafe[0]
    assert np.all(signed_gap(coarse.lower, coarse.upper, np.array(u.lo), np.array(u.hi)) > 0)
    cert = certify(tube, samples=11)
    assert not cert.condition("(iii)").holds
    assert cert.samples > 11  # it refined until the crossing was found


def test_certify_accepts_a_clear_tube_from_a_coarse_start(safe_plan):
    cert = certify(build_tube(safe_plan, "closed-form"), samples=101)
    assert cert.certified


@pytest.mark.parametrize("mode", ["guarded", "paper"])
def test_adaptive_ode_is_finite_at_its_singular_times(safe_plan, mode):
    """φ1 = (h1 - γ)/(t_lower - t) and φ2 = (h2 - γ)/(t2 - t) are 0/0 or c/0 at t_lower and t2."""
    tube = build_tube(safe_plan, "smooth", mode=mode)
    jac = tube.derivatives
    for d in safe_plan.detours:
        for t in (d.t1, d.t_on, d.t_off, d.t2):
            for dt in (0.0, 1e-300, 1e-12, -1e-12, 1e-7):
                for z in (tube.z0, np.full(tube.nz, d.psi), np.full(tube.nz, d.psi + 1.0)):
                    zdot = np.asarray(tube.rhs(t + dt, z)).ravel()
                    assert np.all(np.isfinite(zdot)), (t, dt, z)
                    assert all(np.all(np.isfinite(np.asarray(a))) for a in jac(t + dt, z))
                    assert np.all(np.isfinite(np.asarray(tube.stepper(t + dt, z, 0.01))))


def _short_task():
    """The case study compressed in time to t_c = 4.8e-4 s (every time constant scaled alike)."""
    d = tomllib.loads(builtin_spec_path().read_text())
    scale = 4.8e-4 / d["t_c"]
    d["t_c"] *= scale
    d["tube"]["delta_t"] *= scale
    d["tube"]["delta"] *= scale
    d.setdefault("simulation", {})["dt"] = 1e-7
    return spec_from_dict(d)


def test_integrate_z_on_a_grid_finer_than_a_nanosecond():
    # 10⁶ points over 4.8e-4 s are 4.8e-10 s apart: each value must be the state at its time, as
    # the integration from 0 to that time alone gives it (not z0 repeated).
    spec = _short_task()
    tube = build_tube(plan_for(spec), "smooth")
    ts = np.linspace(0.0, spec.t_c, 10**6)
    dense = tube.integrate_z(ts)[:, 0]
    for k in (1, 10, 451_000, 480_000, 999_999):
        alone = tube.integrate_z(np.array([0.0, ts[k]]))[-1, 0]
        assert dense[k] == pytest.approx(alone, rel=1e-7, abs=1e-9), (k, ts[k])


def test_integrate_z_with_near_duplicate_times():
    spec = _short_task()
    tube = build_tube(plan_for(spec), "smooth")
    t = 2.3e-4
    ts = np.array([0.0, t, t + 1e-15, t + 1e-13, spec.t_c])
    z = tube.integrate_z(ts)[:, 0]
    alone = tube.integrate_z(np.array([0.0, t]))[-1, 0]
    assert z[1] == pytest.approx(alone, rel=1e-7)
    # A time 1e-15 s later is filled by one Euler step: the same state to rounding.
    assert abs(z[2] - z[1]) < 1e-10 and abs(z[3] - z[1]) < 1e-8
    assert z[4] == pytest.approx(tube.integrate_z(np.array([0.0, spec.t_c]))[-1, 0], rel=1e-7)
