"""Each stage takes its own options object: the plan PlanOptions, the tubes TubeOptions, the law
design LawOptions, a run SimOptions (stt_sym.task.options); none reaches into the spec's sections."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from stt_sym.memo import clear_caches
from stt_sym.synthesis import routes
from stt_sym.synthesis.pipeline import synthesize
from stt_sym.synthesis.routes import build_tube, plan_for
from stt_sym.task.options import LawOptions, PlanOptions, Problem, SimOptions, TubeOptions
from stt_sym.task.spec import DisturbanceSettings, builtin_spec_path, load_spec
from stt_sym.task.task import as_task

ROOT = Path(__file__).resolve().parents[1] / "stt_sym"

#: A read of a spec's option sections: ``spec.tube``, ``plan.spec.controller``, ``sp.simulation``…
#: (``syn.tube``, ``controller.tube`` are tubes, not sections, and do not match).
_READ = re.compile(r"\b(\w*spec\w*|sp|problem)\.(tube|controller|simulation)\b")

#: Where no stage reads them any more: the stage packages, and the synthesis and export modules
#: that take the options objects. (Left: the task layer that defines the options, the CLI, the
#: benchmarks and the study, which make specs; synthesis/second_order.py.)
_CLEAN = ("plan", "tubes", "control", "verify", "sim", "export")
_CLEAN_FILES = (
    "synthesis/pipeline.py",
    "synthesis/routes.py",
    "synthesis/law_design.py",
    "synthesis/planar_arm.py",
    "synthesis/rate_loop.py",
)


def _reads(paths) -> dict[str, int]:
    out = {}
    for p in paths:
        lines = [ln for ln in p.read_text().splitlines() if not ln.lstrip().startswith("#")]
        n = sum(len(_READ.findall(ln)) for ln in lines)
        if n:
            out[str(p.relative_to(ROOT))] = n
    return out


def test_no_stage_reads_the_options_from_the_spec():
    paths = [p for d in _CLEAN for p in sorted((ROOT / d).rglob("*.py"))] + [ROOT / f for f in _CLEAN_FILES]
    assert _reads(paths) == {}


def test_the_read_counter_counts_reads():
    # The pattern finds what it is there to find (a counter that matches nothing proves nothing).
    text = "a = spec.tube.d_u\nb = self.plan.spec.tube\nc = syn.tube.kind\nd = problem.simulation.dt\n"
    assert sum(len(_READ.findall(ln)) for ln in text.splitlines()) == 3


@pytest.fixture(scope="module")
def paper():
    return load_spec(builtin_spec_path("paper_case"))


@pytest.mark.parametrize("period", [None, 0.04])
def test_synthesize_takes_the_options_of_each_stage_and_gives_the_spec_routes_design(paper, period):
    plan = dataclasses.replace(PlanOptions.of(paper), d_u=0.06)
    tube = dataclasses.replace(TubeOptions.of(paper), kind="closed-form")
    law = dataclasses.replace(LawOptions.of(paper), kappa=2.0)
    stated = paper.with_options(d_u=0.06, kind="closed-form")
    stated = dataclasses.replace(stated, controller=dataclasses.replace(stated.controller, kappa=2.0))
    clear_caches()
    a = synthesize(as_task(paper), plan=plan, tube=tube, law=law, period=period, w_max=0.1)
    clear_caches()  # no result shared through a cache: each route computes its own
    b = synthesize(stated, period=period, w_max=0.1)
    assert a.spec == b.spec == stated
    assert a.plan == b.plan and a.plan.options == plan and a.tube == b.tube
    assert a.tube.kind == "closed-form" and a.plan.options.d_u == 0.06
    assert (a.controller.kappa, a.controller.law, a.period) == (
        b.controller.kappa,
        b.controller.law,
        b.period,
    )
    assert a.notes == b.notes
    if period is None:
        assert a.controller.kappa == 2.0 and a.sampled is None
    else:
        assert a.sampled.certified == b.sampled.certified and tuple(a.sampled.e_bar) == tuple(b.sampled.e_bar)


def test_the_plan_stage_reads_its_options_object(paper):
    default = plan_for(paper)
    assert default.options == PlanOptions.of(paper)
    wider = dataclasses.replace(PlanOptions.of(paper), d_u=0.07)
    plan = plan_for(paper, options=wider)
    # The plan states the options it was made with; its spec states them too (its margins).
    assert plan.options == wider and plan.spec == paper.with_options(d_u=0.07)
    assert plan == plan_for(paper.with_options(d_u=0.07))
    assert plan.t_end == SimOptions.of(paper).horizon * paper.t_c


def test_a_tube_reads_its_options_object(paper):
    plan = plan_for(paper)
    circumvent = build_tube(plan, options=dataclasses.replace(TubeOptions.of(paper), kind="circumvent"))
    assert circumvent.kind == "circumvent"
    assert circumvent == build_tube(plan_for(paper.with_options(kind="circumvent")))


def test_the_optimal_centres_are_keyed_by_the_problem_and_the_options_they_read(paper):
    plan = plan_for(paper)
    options = TubeOptions.of(paper)
    key = routes._optimal_key(plan, options, None)
    assert Problem.of(paper) in key and not any(isinstance(k, type(paper)) for k in key)
    # What the program does not read (the name, the disturbance, the law) leaves the key as it is.
    other = dataclasses.replace(paper, name="renamed", disturbance=DisturbanceSettings(bound=0.2))
    other = dataclasses.replace(other, controller=dataclasses.replace(other.controller, kappa=3.0))
    assert routes._optimal_key(plan_for(other), TubeOptions.of(other), None) == key
    # A tube option it reads, or a plan option, changes it.
    richer = paper.with_options(width_reward=0.5)
    assert routes._optimal_key(plan_for(richer), TubeOptions.of(richer), None) != key
    cleared = paper.with_options(d_u=0.07)
    assert routes._optimal_key(plan_for(cleared), TubeOptions.of(cleared), None) != key
