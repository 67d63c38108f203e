"""An STT designed for its robot: the input box, a declared model range and the soft law.

Every certified design is run in the held loop against the certificate's own worst cases
(outward bang-bang and the greedy one-step disturbance), on the model and on plants at the ends of
the declared range; the certificate's claims (|e_i| ≤ ē_i, |u_i| ≤ peak ≤ u_max) are checked there.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stt_sym.bench.sampled import random_task
from stt_sym.cli import main
from stt_sym.control.law import Law
from stt_sym.errors import PlanError
from stt_sym.sim.held import simulate_held
from stt_sym.synthesis.pipeline import synthesize
from stt_sym.task.spec import builtin_spec_path, load_spec
from stt_sym.task.systems import system_for
from stt_sym.verify.sampled import _phi

RK4_TOL = 1e-6  # the held simulation's own error on |e| (RK4 with 4-8 substeps)


@pytest.fixture(scope="module")
def paper_spec():
    return load_spec(builtin_spec_path("paper_case"))


def _check_held(spec, syn, plant, w, disturbances=("outward", "greedy"), u_max=math.inf):
    cert = syn.sampled
    law = syn.controller.law_spec
    for d in disturbances:
        run = simulate_held(spec, syn.tube, law, plant, syn.period, w_max=w, disturbance=d, substeps=4)
        assert run.satisfied, d
        assert np.all(run.max_abs_e <= np.array(cert.e_bar) + RK4_TOL), (d, run.max_abs_e, cert.e_bar)
        assert np.all(run.max_abs_u <= np.array(cert.u_peak) * (1 + 1e-9) + 1e-12), (d, run.max_abs_u)
        assert np.all(run.max_abs_u <= u_max), (d, run.max_abs_u, u_max)  # the box never clips


# --- the soft law and its one-step bound ------------------------------------------------------------


def test_soft_law_is_odd_monotone_and_flat_inside():
    law = Law("soft", 3.0, interior=0.2)
    e = np.linspace(0, 1, 1001)
    psi = law.psi(e)
    assert psi[0] == 0 and np.isclose(psi[-1], 1.0) and np.all(np.diff(psi) > 0)
    assert np.all(psi <= e + 1e-15)  # weaker than the bounded law at every |e| < 1
    assert np.isclose(law.dpsi_max(0.0), 0.2) and np.isclose(law.dpsi_max(1.0), 3 - 2 * 0.2)
    assert np.all(np.diff(np.diff(psi)) >= -1e-15)  # convex: the certificate's argument applies


@pytest.mark.parametrize("interior", [0.05, 0.2, 0.6])
def test_soft_law_one_step_bound_is_exact(interior):
    """max over [0, ē] of q(e) = e - k ψ(e): the closed-form stationary point against a dense grid."""
    law = Law("soft", 1.0, interior=interior)
    rng = np.random.default_rng(1)
    k = rng.uniform(0.05, 3.0, 200)
    e_bar = rng.uniform(0.01, 1.0, 200)
    q_max, q_min = _phi(law, k, e_bar)
    for kk, eb, hi, lo in zip(k, e_bar, q_max, q_min):
        e = np.linspace(0, eb, 20001)
        q = e - kk * law.psi(e)
        assert hi >= q.max() - 1e-12 and hi <= q.max() + 1e-6  # sound and tight
        assert lo <= q.min() + 1e-12


def test_soft_law_expression_matches_its_certificate_form(paper_spec):
    syn = synthesize(paper_spec, kind="closed-form", period=0.05, w_max=0.3, check=False)
    ctrl = dataclasses.replace(syn.controller, law="soft", kappa=4.0, interior=0.3)
    t, z = 10.0, np.zeros(0)
    lo, up = (np.asarray(a.full()).ravel() for a in syn.tube.bounds(t, z))
    c, r = 0.5 * (lo + up), 0.5 * (up - lo)
    f = ctrl.function
    u0 = np.asarray(f(t, c, z)[0].full()).ravel()  # at e = 0 the feedback vanishes: u = ċ
    for e in (-0.9, -0.3, 0.0, 0.4, 0.99, 1.5):
        u = np.asarray(f(t, c + e * r, z)[0].full()).ravel()
        mag = ctrl.law_spec.magnitude(min(abs(e), 1.0), r)
        assert np.allclose(u - u0, -np.sign(e) * mag, rtol=1e-12, atol=1e-12), e


# --- the input box ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("h", "w"), [(0.1, 0.5), pytest.param(0.02, 0.6, marks=pytest.mark.slow)])
def test_case_study_certified_and_met_under_a_unit_input_box(paper_spec, h, w):
    syn = synthesize(paper_spec, kind="optimal", period=h, w_max=w, u_max=1.0, check=False)
    cert = syn.sampled
    assert cert.certified, cert.reason
    assert max(cert.u_peak) <= 1.0
    _check_held(paper_spec, syn, syn.system, w, u_max=1.0)


def test_a_box_too_small_is_refused_with_one_line(paper_spec, capsys):
    with pytest.raises(PlanError, match="no controller holds any tube"):
        synthesize(paper_spec, kind="optimal", period=0.1, w_max=0.5, u_max=0.3, check=False)
    rc = main(
        ["check", "paper_case", "--tube", "optimal", "--period", "0.1", "--w-max", "0.5", "--u-max", "0.3"]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "u_max=0.3" in err[0]


def test_the_paper_tubes_under_a_unit_box_name_the_smallest_box_that_certifies(paper_spec):
    with pytest.raises(PlanError) as info:
        synthesize(paper_spec, kind="closed-form", period=0.1, w_max=0.5, u_max=1.0, check=False)
    msg = str(info.value)
    assert "smallest certified peak |u| found is" in msg and "--tube optimal" in msg
    needed = float(msg.split("found is ")[1].split(";")[0])
    ok = synthesize(paper_spec, kind="closed-form", period=0.1, w_max=0.5, u_max=needed * 1.001, check=False)
    assert ok.sampled.certified and max(ok.sampled.u_peak) <= needed * 1.001


def test_bad_u_max_is_one_line(capsys):
    for bad in ("-1", "nan", "0"):
        rc = main(["check", "paper_case", "--period", "0.1", "--u-max", bad])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and "--u-max" in err[0], (bad, err)
    rc = main(["check", "paper_case", "--u-max", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "give --period" in err[0]


# --- the declared model range -------------------------------------------------------------------------


@pytest.mark.slow
def test_an_actuator_twice_the_model_is_certified_over_the_declared_range(paper_spec):
    spec = dataclasses.replace(
        paper_spec, system=dataclasses.replace(paper_spec.system, gain_range=(0.5, 2.0))
    )
    syn = synthesize(spec, kind="optimal", period=0.02, w_max=1.0, check=False)
    assert syn.sampled.certified, syn.sampled.reason
    nominal = system_for(paper_spec)
    # κ h g stays below 2 over the range: the dead-beat gain of the nominal model would not.
    assert syn.controller.kappa * 0.02 * 2.0 < 2.0
    for s in (0.5, 2.0):
        _check_held(spec, syn, nominal.with_input_scale(s), 1.0, disturbances=("outward",))


def test_gain_range_scales_the_stated_bounds():
    spec = load_spec(builtin_spec_path("paper_case"))
    base = system_for(spec)
    ranged = base.with_gain_range(0.5, 2.0)
    lo, hi = np.zeros((1, 3)), np.ones((1, 3))
    a, b = base.model_bounds(lo, hi), ranged.model_bounds(lo, hi)
    assert np.allclose(b.g_diag_lo, 0.5 * a.g_diag_lo) and np.allclose(b.g_diag_hi, 2.0 * a.g_diag_hi)
    assert np.allclose(b.g_off, 2.0 * a.g_off) and np.allclose(b.drift, a.drift)


# --- property: every certified design holds under its worst cases -------------------------------------


def _designs(count: int, seed: int, only: frozenset[int] | None = None):
    """Random tasks × tube kinds × periods × w̄ × u_max × declared gain ranges, each designed by
    :func:`synthesize` (the input box fitted as the pipeline does); refusals are yielded too.
    With ``only``, just the designs of those indices (0-based) are synthesised and yielded; the
    others are drawn all the same, so design k is the same whatever ``only`` is."""
    rng = np.random.default_rng(seed)
    made = tries = 0
    while made < count and tries < 20 * count:
        tries += 1
        spec = random_task(rng)
        if spec is None:
            continue
        lo = float(rng.choice([1.0, rng.uniform(0.5, 1.0)]))
        hi = float(rng.choice([1.0, rng.uniform(1.0, 2.5)]))
        spec = dataclasses.replace(spec, system=dataclasses.replace(spec.system, gain_range=(lo, hi)))
        kind = str(rng.choice(["closed-form", "optimal"]))
        h = float(np.exp(rng.uniform(np.log(5e-3), np.log(0.2))))
        if round(spec.simulation.horizon * spec.t_c / h) > 3000:
            h = spec.simulation.horizon * spec.t_c / 3000
        w = float(rng.uniform(0.0, 1.0))
        u_max = float(rng.choice([math.inf, rng.uniform(1.0, 4.0)]))
        made += 1
        if only is not None and made - 1 not in only:
            continue
        try:
            syn = synthesize(spec, kind=kind, period=h, w_max=w, u_max=u_max, check=False)
        except PlanError as exc:
            yield spec, None, h, w, u_max, (lo, hi), str(exc)
            continue
        yield spec, syn, h, w, u_max, (lo, hi), syn.sampled


def _check_designs(only: frozenset[int]) -> tuple[int, int, int]:
    """(certified, certified under a finite box, refused) over designs ``only`` of the 10 of seed
    12, each certified design run on the plants at both ends of its declared range against both
    worst-case pushes."""
    certified = boxed = refused = 0
    for spec, syn, _h, w, u_max, (lo, hi), cert in _designs(10, seed=12, only=only):
        if syn is None:
            refused += 1
            assert cert.startswith("controller.u_max=") and "\n" not in cert
            continue
        if not cert.certified:
            continue
        certified += 1
        boxed += math.isfinite(u_max)
        assert max(cert.u_peak) <= u_max
        nominal = system_for(
            dataclasses.replace(spec, system=dataclasses.replace(spec.system, gain_range=(1.0, 1.0)))
        )
        for s in sorted({lo, hi}):
            _check_held(spec, syn, nominal.with_input_scale(s), w, u_max=u_max)
    return certified, boxed, refused


#: Designs of the quick test (one of each verdict, the boxed ones among them); the rest are ``slow``.
QUICK_DESIGNS = frozenset({1, 3, 4, 7})


def test_property_every_certified_design_holds_under_outward_and_greedy_pushes():
    """Measured for seed 12: 5 of the 10 designs certify (two under a finite box), three are refused
    by the input box with one line. This test checks designs 2, 4, 5 and 8 of the 10 (one not
    certified, the two certified under a box, one refused); the next, ``slow``, the other six."""
    assert _check_designs(QUICK_DESIGNS) == (2, 2, 1)


@pytest.mark.slow
def test_property_every_certified_design_holds_on_the_other_designs():
    """Designs 1, 3, 6, 7, 9 and 10 of seed 12: three certified without a box, two refused."""
    assert _check_designs(frozenset(range(10)) - QUICK_DESIGNS) == (3, 0, 2)
