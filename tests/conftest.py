"""Shared fixtures: the paper's case study, planned once per session (plans are immutable)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from stt_sym import builtin_spec_path, load_spec, plan_for

# MPC solves interpreted in the tests (workers inherit it): a JIT compile costs 10–30 s per NLP on a
# machine without the solver cache, more than it saves here; tests/test_mpc.py compiles one itself.
os.environ.setdefault("STT_SYM_MPC_JIT", "0")


#: Files that take longest, run first: with one worker per core (``dev.py test``) each starts on one
#: of them and the shorter files fill in around them.
LONGEST_FIRST = (
    "test_paper.py",
    "test_moving.py",
    "test_optimal.py",
    "test_cli.py",
    "test_runner.py",
    "test_sampled.py",
    "test_codegen.py",
    "test_design.py",
    "test_study_failures.py",
    "test_cbf_qp.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept otherwise


def _nonfinite_states(t, x, bads, together=False):
    """(ts, xs): (t, x) with each entry, t first, replaced by each value of ``bads`` in turn (and,
    ``together``, every entry at once after each value's single ones)."""
    ts, xs = [], []
    for bad in bads:
        for j in range(1 + len(x)):
            tj, xj = t, np.array(x, dtype=float)
            if j == 0:
                tj = bad
            else:
                xj[j - 1] = bad
            ts.append(tj)
            xs.append(xj)
        if together:
            ts.append(bad)
            xs.append(np.full(len(x), bad))
    return np.array(ts), np.array(xs)


@pytest.fixture(scope="session")
def nonfinite_states():
    """``nonfinite_states(t, x, bads, together=False)``: the non-finite (or huge) states around
    (t, x) that a generated controller must answer finitely (:func:`_nonfinite_states`)."""
    return _nonfinite_states


@pytest.fixture(scope="session")
def narrow_gap_spec():
    """Two disks leaving a 0.15 m gap on the diagonal of a 10 m task (t_c = 20 s): the detour plan
    clears them, but the smooth tube's bend there is fast for a held input."""
    from stt_sym.task.spec import spec_from_dict

    return spec_from_dict(
        {
            "t_c": 20.0,
            "initial": {"lo": [0.0, 0.0], "hi": [1.0, 1.0]},
            "target": {"lo": [9.0, 9.0], "hi": [10.0, 10.0]},
            "unsafe": [
                {"shape": "disk", "center": [4.2, 5.8], "radius": 1.05},
                {"shape": "disk", "center": [5.8, 4.2], "radius": 1.05},
            ],
        }
    )


@pytest.fixture(scope="session")
def paper_spec():
    return load_spec(builtin_spec_path("paper_case"))


@pytest.fixture(scope="session")
def safe_plan(paper_spec):
    return plan_for(paper_spec)


@pytest.fixture(scope="session")
def paper_rule_plan(paper_spec):
    return plan_for(paper_spec, rule="paper")
