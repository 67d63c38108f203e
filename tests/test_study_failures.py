"""A study that survives: dead workers, resumed studies, concurrent solver caches, compiled-code timings."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from stt_sym import builtin_spec_path, load_spec
from stt_sym.cli import main
from stt_sym.study import engine as st
from stt_sym.study import execution
from stt_sym.study import methods as registry
from stt_sym.study.report import TIMING_FIELDS

ROOT = Path(__file__).resolve().parents[1]
PARENT = os.getpid()


@pytest.fixture(scope="module")
def small_spec():
    return load_spec(builtin_spec_path("figure1"))


def _killing(token: str, seed: int, log: Path, *, times: int | None):
    """A method that is stt-closed-form, except that building it for ``seed`` SIGKILLs its
    process the first ``times`` times (None: always). Every build for that seed is logged."""
    base = registry.method_info("stt-closed-form")

    def factory(spec, **kw):
        if spec.disturbance.seed == seed:
            with open(log, "a") as fh:
                fh.write(f"{os.getpid()}\n")
            if times is None or len(log.read_text().splitlines()) <= times:
                if os.getpid() == PARENT:  # never the test process itself
                    raise RuntimeError("the killing method ran in the test process")
                os.kill(os.getpid(), signal.SIGKILL)
        return base.factory(spec, **kw)

    return registry.MethodInfo(token, factory, f"stt-closed-form, killed at seed {seed}", saturates=True)


def _strip(rows):
    return [
        {k: v for k, v in r.to_dict().items() if k not in (*TIMING_FIELDS, "method", "label")} for r in rows
    ]


def test_a_killed_worker_costs_nothing_its_unit_is_retried_in_a_fresh_process(
    small_spec, tmp_path, monkeypatch
):
    log = tmp_path / "builds"
    monkeypatch.setitem(registry._REGISTRY, "test-killed-once", _killing("test-killed-once", 1, log, times=1))
    tasks = st.make_tasks(small_spec, ["stt-closed-form", "test-killed-once"], 3, period=0.1, bound=0.3)
    assert [len(u) for u in execution._units(tasks, 25)] == [6]  # one unit: the kill takes all six runs down
    study = st.run_study(tasks, workers=2)
    builds = log.read_text().split()
    assert len(builds) == 2 and builds[0] != builds[1]  # killed once, then built in a fresh process
    assert [(r.method, r.seed, r.status) for r in study.rows] == [(t.method, t.seed, "ok") for t in tasks]
    # The retried runs are the runs: the killed method is stt-closed-form under another token.
    assert _strip(study.rows[0::2]) == _strip(study.rows[1::2])


def test_a_run_that_always_kills_its_worker_becomes_an_error_row_and_the_others_stay(
    small_spec, tmp_path, monkeypatch, capsys
):
    log = tmp_path / "builds"
    monkeypatch.setitem(registry._REGISTRY, "test-killed", _killing("test-killed", 1, log, times=None))
    out = tmp_path / "study"
    argv = [
        "compare",
        "figure1",
        "--methods",
        "stt-closed-form,test-killed",
        "--runs",
        "3",
        "--period",
        "0.1",
    ]
    argv += ["--bound", "0.3", "--out", str(out), "--workers", "2", "--quiet", "--no-native-timing"]
    assert main(argv) == 1  # the study completes and says that some runs ended in error
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "1 of 6 runs ended in error" in err and "SIGKILL" in err
    rows = json.loads((out / "results.json").read_text())
    assert [(r["method"], r["seed"]) for r in rows] == [
        (m, s) for s in range(3) for m in ("stt-closed-form", "test-killed")
    ]
    bad = [r for r in rows if r["status"] == "error"]
    assert [(r["method"], r["seed"]) for r in bad] == [("test-killed", 1)]
    assert "worker process killed by SIGKILL" in bad[0]["error"] and bad[0]["satisfied"] is False
    assert all(r["satisfied"] for r in rows if r["status"] == "ok")  # every other run has its row
    # Twice in its unit, then twice alone, each time in a fresh process.
    assert len(set(log.read_text().split())) == 4
    summary = {s["method"]: s for s in json.loads((out / "summary.json").read_text())}
    assert summary["test-killed"]["errors"] == 1 and summary["test-killed"]["successes"] == 2
    assert summary["test-killed"]["runs"] == 3 and summary["stt-closed-form"]["errors"] == 0
    assert json.loads((out / "study.json").read_text())["errors"] == 1


def test_a_unit_that_raises_is_retried_and_then_reported(small_spec, monkeypatch):
    calls = []
    base = registry.method_info("stt-closed-form")

    def factory(spec, **kw):
        calls.append(spec.disturbance.seed)
        if spec.disturbance.seed == 0:
            raise FloatingPointError("the solver\ngave up")
        return base.factory(spec, **kw)

    monkeypatch.setitem(
        registry._REGISTRY, "test-raises", registry.MethodInfo("test-raises", factory, "x", saturates=True)
    )
    tasks = st.make_tasks(small_spec, ["test-raises"], 2, period=0.1, bound=0.3)
    rows = st.run_study(tasks, workers=1).rows
    assert [r.status for r in rows] == ["error", "ok"]
    assert rows[0].error == "FloatingPointError: gave up (failed on every attempt)"
    assert calls.count(0) == 4 and rows[1].satisfied  # unit twice, then alone twice


def _compare(out, *extra):
    argv = ["compare", "figure1", "--methods", "stt-closed-form,cbf-qp", "--runs", "2"]
    argv += [
        "--sweep",
        "period=0.05,0.1",
        "--bound",
        "0.3",
        "--workers",
        "1",
        "--quiet",
        "--no-native-timing",
    ]
    return main([*argv, *extra, *(["--out", str(out)] if out else [])])


@pytest.mark.slow
def test_a_method_without_a_design_for_the_task_gives_error_rows_and_the_study_goes_on(tmp_path, capsys):
    """The smooth tube has no plan around crossing_disk's moving disk (a PlanError): its runs are
    error rows saying why, the optimal tube's runs are there, every file is written, exit 1."""
    out = tmp_path / "study"
    argv = ["compare", "crossing_disk", "--methods", "stt-smooth,stt-optimal", "--runs", "2"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 1
    rows = json.loads((out / "results.json").read_text())
    smooth = [r for r in rows if r["method"] == "stt-smooth"]
    optimal = [r for r in rows if r["method"] == "stt-optimal"]
    assert len(smooth) == 2 and all(r["status"] == "error" and "no design" in r["error"] for r in smooth)
    assert len(optimal) == 2 and all(r["status"] == "ok" for r in optimal)
    summary = {r["method"]: r for r in json.loads((out / "summary.json").read_text())}
    assert summary["stt-smooth"]["errors"] == 2 and summary["stt-smooth"]["successes"] == 0
    assert (out / "summary.md").is_file() and (out / "effort_distribution.png").is_file()


def test_resume_runs_only_what_the_journal_lacks_and_refuses_other_settings(tmp_path, capsys, monkeypatch):
    out = tmp_path / "study"
    assert _compare(out, "--save-trajectories") == 0
    full = json.loads((out / "results.json").read_text())
    lines = (out / st.JOURNAL).read_text().splitlines()
    assert len(lines) == 1 + 2  # the settings, then one line per unit (one per sweep point here)
    head = json.loads(lines[0])
    assert head["settings"]["runs"] == 2 and head["tasks"] == 8
    # The study stopped after its first unit, while the second line was being written.
    (out / st.JOURNAL).write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][: len(lines[2]) // 2])
    for name in ("results.json", "summary.json"):
        (out / name).unlink()
    built = []
    base = registry.method_info("cbf-qp")
    monkeypatch.setitem(
        registry._REGISTRY,
        "cbf-qp",
        registry.MethodInfo("cbf-qp", lambda spec, **kw: built.append(1) or base.factory(spec, **kw), "x"),
    )
    capsys.readouterr()
    assert _compare(None, "--save-trajectories", "--resume", str(out)) == 0
    assert "8 runs, 4 of them from the journal" in capsys.readouterr().out
    assert len(built) == 2  # the second sweep point's cbf-qp runs only
    again = json.loads((out / "results.json").read_text())
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows]  # noqa: E731
    assert strip(again) == strip(full)
    assert len(list((out / "trajectories").rglob("seed*.csv"))) == 8
    # Other settings: one line, exit 2, the journal untouched.
    before = (out / st.JOURNAL).read_text()
    assert _compare(None, "--runs", "3", "--resume", str(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the stored study has runs=2, this command runs=3" in err
    assert (out / st.JOURNAL).read_text() == before
    assert _compare(None, "--resume", str(tmp_path / "nothing")) == 2
    assert "no study journal (runs.jsonl) there" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()


_BUILD = textwrap.dedent(
    """
    import sys, time
    import casadi as ca
    from comparisons import mpc
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    nlp = {"x": x, "p": p, "f": (x[0] - p) ** 2 + (x[1] - 2 * p) ** 2 + x[0] * x[1], "g": x[0] + x[1]}
    while time.time() < float(sys.argv[1]):  # start together
        time.sleep(0.005)
    solver, how = mpc._nlpsol("tiny", "ipopt", nlp, mpc.IPOPT_OPTIONS, True)
    res = solver(x0=0, p=1.0, lbg=-10, ubg=10)
    print(how, *res["x"].full().ravel())
    """
)


@pytest.mark.slow  # two processes compile one solver (CI runs it)
def test_two_processes_building_the_same_jit_solver_at_once_neither_corrupt_nor_crash(tmp_path):
    import time

    env = {**os.environ, "STT_SYM_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    start = str(time.time() + 4.0)  # both are past their imports by then
    procs = [  # four: two build at once, and the loads overlap
        subprocess.Popen(
            [sys.executable, "-c", _BUILD, start],
            env=env,
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(4)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [e for _, e in outs]  # e.g. -7: SIGBUS
    hows = sorted(o.split()[0] for o, _ in outs)
    assert hows == ["cached"] * 3 + ["compiled"], outs  # one compiled under the lock, the others loaded it
    for o, _ in outs:  # the minimum of (x0 - 1)² + (x1 - 2)² + x0 x1 is x = (0, 2), inside the bounds
        assert np.allclose([float(v) for v in o.split()[1:]], [0.0, 2.0], atol=1e-6)
    cache = tmp_path / "cache"
    files = sorted(p.name for p in cache.iterdir() if p.is_file())
    assert sorted(Path(n).suffix for n in files) == [".casadi", ".lock", ".lock"], files
    assert "loads.lock" in files
    # No compile input, partial artefact or library copy is left (each load unlinks its copy of
    # the embedded library once mapped, so no load rewrites a file another process has mapped).
    assert [p for d in cache.iterdir() if d.is_dir() for p in d.iterdir()] == []


def test_every_method_reports_its_compiled_time_beside_the_python_call(small_spec):
    for token, what in (("cbf-qp", "OSQP update + solve"), ("mpc", "fatrop's own time_total")):
        _m, _res, row = st.run_method(small_spec, token, period=0.1)
        assert row.compute_native_what.startswith(what)
        # The solver's own time is part of the call from Python, so it is the smaller.
        assert 0 < row.compute_native_us < row.decision_time_median_us
    tasks = st.make_tasks(
        small_spec, ["stt-closed-form", "stt-smooth-ideal", "cbf-qp"], 1, period=0.1, bound=0.3
    )
    rows = st.run_study(tasks, workers=1, native=True).rows
    assert rows[0].compute_native_what.startswith("generated C stt_tick (h = 0.1 s)")
    assert rows[1].compute_native_what.startswith("generated C stt_control")
    for r in rows[:2]:  # a generated C call: well under the Python call (~100x on this machine)
        assert 0 < r.compute_native_us < 0.1 * r.decision_time_median_us
    assert rows[2].compute_native_what == "OSQP update + solve"


def test_a_state_disturbance_study_times_the_generated_law_too(tmp_path):
    """Under the worst push (a disturbance of the state, which the exported plant cannot state)
    the STT row's generated C tick is still timed: the timed call is the law's, generated with a
    quiet plant; the study exits 0."""
    out = tmp_path / "worst"
    argv = ["compare", "paper_case", "--methods", "stt-optimal", "--runs", "1", "--bound", "0.5"]
    argv += ["--period", "0.1", "--u-max", "1", "--disturbance", "worst", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    (row,) = json.loads((out / "results.json").read_text())
    assert row["disturbance"]["kind"] == "worst" and row["compute_native_us"] > 0
    assert "generated C stt_tick" in row["compute_native_what"]
