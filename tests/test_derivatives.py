"""Derivative checks pass on every built-in task and tube, and can fail."""

from __future__ import annotations

import pytest

from stt_sym import builtin_spec_path, load_spec, synthesize
from stt_sym.export.derivatives import check_derivatives, law_diagonal_closed_form
from stt_sym.task.spec import builtin_specs

#: Built-in tasks the detour tubes handle (crossing_disk is for the minimum-effort tube only).
DETOUR_TASKS = [
    n for n in builtin_specs() if n not in ("crossing_disk", "unicycle_arena") and not n.startswith("double_integrator")
]  # (a robot: its own tests)


@pytest.mark.parametrize("name", DETOUR_TASKS)
@pytest.mark.parametrize(
    ("kind", "mode"),
    [("closed-form", None), ("smooth", "guarded"), ("smooth", "paper"), ("circumvent", None)],
)
def test_derivatives_pass_on_every_builtin_task(name, kind, mode):
    spec = load_spec(builtin_spec_path(name))
    report = check_derivatives(synthesize(spec, kind=kind, mode=mode, check=False), points=60)
    assert report.passed, report.summary()


def test_a_wrong_hand_formula_is_caught(paper_spec, safe_plan):
    syn = synthesize(paper_spec, kind="closed-form", plan=safe_plan, check=False)

    def missing_chain_factor(x, lo, up, kappa):  # forgets de/dx = 2/γ_d
        return law_diagonal_closed_form(x, lo, up, kappa) * (up - lo) / 2

    report = check_derivatives(syn, points=40, law_diagonal=missing_chain_factor)
    failed = [c for c in report.checks if not c.passed]
    assert [(c.name, c.reference) for c in failed] == [("du/dx", "closed form (diagonal)")]
    assert not report.passed
