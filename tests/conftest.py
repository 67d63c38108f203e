"""Shared fixtures: the paper's case study, planned once per session (plans are immutable)."""

from __future__ import annotations

import os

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
