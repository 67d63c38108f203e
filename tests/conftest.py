"""Shared fixtures: the paper's case study, planned once per session (plans are immutable)."""

from __future__ import annotations

import os

import pytest

from stt_sym import builtin_spec_path, load_spec, plan_for

# MPC solves interpreted in the tests (workers inherit it): a JIT compile costs 10–30 s per NLP on a
# machine without the solver cache, more than it saves here; tests/test_mpc.py compiles one itself.
os.environ.setdefault("STT_SYM_MPC_JIT", "0")


@pytest.fixture(scope="session")
def paper_spec():
    return load_spec(builtin_spec_path("paper_case"))


@pytest.fixture(scope="session")
def safe_plan(paper_spec):
    return plan_for(paper_spec)


@pytest.fixture(scope="session")
def paper_rule_plan(paper_spec):
    return plan_for(paper_spec, rule="paper")
