"""Memoised design steps give what a fresh computation gives, whatever ran before."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from stt_sym.control.law import Law
from stt_sym.study.engine import make_tasks, mark_native, run_study, run_task
from stt_sym.study.methods import stt_synthesis
from stt_sym.synthesis.law_design import design_law
from stt_sym.task.systems import system_for
from stt_sym.tubes import ClosedFormTube
from stt_sym.verify import sampled
from stt_sym.verify.sampled import certify_sampled


def test_a_held_loop_certificate_is_computed_once_per_argument_values(paper_spec, safe_plan):
    tube = ClosedFormTube(safe_plan)
    system = system_for(paper_spec)
    law = Law("feedforward", 5.0)
    a = certify_sampled(tube, system, 0.1, 0.2, law)
    assert certify_sampled(tube, system, 0.1, 0.2, Law("feedforward", 5.0)) is a  # equal values hit
    b = certify_sampled(tube, system, 0.1, 0.3, law)  # another w̄ is another certificate
    assert b is not a and b.w_max == 0.3
    # A fresh computation (memo cleared) gives the same certificate.
    sampled._CERTIFICATES.clear()
    fresh = certify_sampled(tube, system, 0.1, 0.2, law)
    assert fresh is not a
    assert fresh.status == a.status and fresh.e_bar == a.e_bar and fresh.u_peak == a.u_peak


def test_memo_is_bounded_per_tube(paper_spec, safe_plan, monkeypatch):
    tube = ClosedFormTube(safe_plan)
    system = system_for(paper_spec)
    monkeypatch.setattr(sampled, "_CERTIFICATES_PER_TUBE", 3)
    for k in range(5):
        certify_sampled(tube, system, 0.1, 0.0, Law("bounded", 2.0 + k))
    assert len(sampled._CERTIFICATES[tube]) == 3


def test_design_after_other_designs_equals_the_design_in_a_fresh_process(paper_spec, safe_plan):
    """Same law and certificate in a fresh process and after other calls on the same tube."""
    tube = ClosedFormTube(safe_plan)
    system = system_for(paper_spec)
    for h, w in ((0.05, 0.0), (0.1, 0.5), (0.02, 0.3)):  # other designs first, filling the memo
        design_law(tube, system, h, w, u_max=2.0)
    law, cert = design_law(tube, system, 0.1, 0.2, u_max=2.0)
    code = (
        "from stt_sym import builtin_spec_path, load_spec, plan_for\n"
        "from stt_sym.synthesis.law_design import design_law\n"
        "from stt_sym.task.systems import system_for\n"
        "from stt_sym.tubes import ClosedFormTube\n"
        "spec = load_spec(builtin_spec_path('paper_case'))\n"
        "law, c = design_law(ClosedFormTube(plan_for(spec)), system_for(spec), 0.1, 0.2, u_max=2.0)\n"
        "print(repr((law.shape, law.kappa, c.status, c.e_bar, c.u_peak)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == repr((law.shape, law.kappa, cert.status, cert.e_bar, cert.u_peak))


def test_a_study_and_its_native_timing_share_one_synthesis(paper_spec):
    kw = dict(w_max=0.2, period=0.1, overrides={}, u_max=np.inf)
    a = stt_synthesis("stt-closed-form", paper_spec, **kw)
    again = stt_synthesis("stt-closed-form", paper_spec, **kw)
    assert again.tube is a.tube and again.sampled is a.sampled  # the same design, not a new one
    b = stt_synthesis("stt-closed-form", paper_spec, **{**kw, "w_max": 0.3})
    assert b is not a and b.sampled.w_max == 0.3


@pytest.mark.slow  # compiles and times C code (CI runs it)
def test_the_worker_that_runs_a_study_points_first_stt_task_times_its_c_call(paper_spec):
    tasks = make_tasks(paper_spec, ["stt-closed-form", "cbf-qp"], runs=2, period=0.1, bound=0.2)
    marked = mark_native(tasks)
    native = [t for t in marked if t.native]
    assert [t.method for t in native] == ["stt-closed-form"]  # one per STT group, no baseline
    row = run_task(native[0]).row  # timed where it ran, on that run's synthesis
    assert row.compute_native_us is not None and row.compute_native_what.startswith("generated C stt_tick")
    rows = run_study(tasks, workers=1, native=True).rows
    stt = [r for r in rows if r.method == "stt-closed-form"]
    assert len({(r.compute_native_us, r.compute_native_what) for r in stt}) == 1  # shared by the group


def test_the_seeds_of_every_disturbance_class_share_one_unit_and_one_design(paper_spec):
    """The design sees the bound w̄ only, so a seed's runs under two disturbance classes share a
    unit, and in it one tube; the synthesis is stated for each run's own spec."""
    from stt_sym.study import engine as st

    tasks = []
    for kind in ("bias", "adversarial"):
        tasks += make_tasks(paper_spec, ["stt-closed-form"], 2, period=0.1, bound=0.2, disturbance=kind)
    assert [len(u) for u in st._units(tasks, 25)] == [4]  # one unit: 2 seeds × 2 classes
    specs = [st.task_spec(t) for t in tasks]
    assert specs[0].x0 == specs[2].x0 and specs[0].disturbance != specs[2].disturbance
    kw = dict(w_max=0.2, period=0.1, overrides={}, u_max=np.inf)
    a, b = (stt_synthesis("stt-closed-form", s, **kw) for s in (specs[0], specs[2]))
    assert a.tube is b.tube and a.controller is b.controller  # one design for both classes
    assert a.spec == specs[0] and b.spec == specs[2]  # each stated for its own task
    other = stt_synthesis("stt-closed-form", specs[1], **kw)  # another seed: another x0
    assert other.sampled is not a.sampled
