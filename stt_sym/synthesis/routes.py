"""Route search: the plan and the tube of a task, kept only once the sound certifier agrees.

The planner (:mod:`stt_sym.plan.detours`) and the minimum-effort program
(:mod:`stt_sym.tubes.optimal`) propose candidates in pure numbers; this layer sits above the
certifier (:mod:`stt_sym.verify.certify`) and decides between them:

* :func:`plan_for` — the first detour plan, best first, whose combined closed-form tube is clear of
  every obstacle on the search grid *and* proven clear: by the grid itself when its clearance
  exceeds what the tube's proven speed can lose between two grid points
  (:func:`stt_sym.plan.detours.grid_proves_clearance`), by the certifier otherwise (the grid can
  step over a fast bend);
* :func:`route_alternatives` — the plan, then every distinct plan with forced sides;
* :func:`optimal_tube` — the minimum-effort tube: the shortest centre path, then the planner's
  certified routes, each solved as a QP and certified; the cheapest certified one is kept;
* :func:`build_tube` — the tube of a kind on a plan (the one factory of the library).

Everything here is a pure function of (spec, rule, system) and options, so results are memoised
per process by value, in bounded caches; a plan by the problem, what planning reads of the
options (:class:`~stt_sym.task.options.PlanOptions`) and the system.
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
from collections.abc import Callable

import numpy as np

from stt_sym.errors import PlanError, SpecError
from stt_sym.memo import memo
from stt_sym.plan.detours import Plan, bare_plan, detour_candidates, grid_proves_clearance, reindexed
from stt_sym.task.options import PlanOptions, Problem, TubeOptions, spec_with
from stt_sym.task.spec import TUBE_KINDS, Spec
from stt_sym.task.systems import ControlAffineSystem
from stt_sym.task.task import Task, as_task
from stt_sym.tubes import ClosedFormTube, Tube, detour_tube
from stt_sym.tubes.optimal import (
    CentreSpline,
    OptimalTube,
    fit_centre,
    required_speed,
    route_guess,
    shortest_route,
)
from stt_sym.verify.certify import certify

__all__ = ["build_tube", "optimal_tube", "plan_for", "route_alternatives"]


#: Plans already made in this process, by (problem, plan options, system) (:func:`_plan_key`): a
#: plan is a pure function of them and immutable, and a study asks for the same task's plan once
#: per method.
_PLANS = memo("plans", 256, "detour plans by (problem, plan options, system)")
#: Minimum-effort centres and their certificates, by what the program reads (:func:`_optimal_key`).
_OPTIMAL = memo(
    "optimal-centres",
    16,
    "minimum-effort tube solutions by (problem, plan and tube options, system, segments)",
)
#: Tubes already built, by (plan, kind, mode): a tube is immutable and builds its CasADi
#: expressions, certificate and kinematics once, so every run on the same plan shares them.
_TUBES = memo("tubes", 64, "detour tubes by (plan, kind, mode)")


def plan_for(
    spec: Spec | Task,
    *,
    rule: str | None = None,
    system: ControlAffineSystem | None = None,
    cache: bool = True,
    options: PlanOptions | None = None,
) -> Plan:
    """Plan the detours of a task (docs/design.md §2.3–2.6), memoised per process (``cache``).

    Parameters
    ----------
    spec : Spec
    rule : {"safe", "paper"}, optional
        Overrides the dimension rule of ``options``.
    options : PlanOptions, optional
        What planning reads of the options (default: the spec's, ``PlanOptions.of(spec)``). The
        plan's spec states them (:func:`~stt_sym.task.options.spec_with`; the rule stays a choice
        of the call).
    system : ControlAffineSystem, optional
        The plant (default: the task's built-in model); its region of Assumption 2 bounds the
        sets and every detour level. The plan carries it to every later stage.
    cache : bool
        Reuse the plan of an earlier call with the same problem, plan options (``rule``
        resolved) and system in this process (False: plan afresh, e.g. to time the planner).

    Raises
    ------
    SpecError
        When S or T leaves the model's region of Assumption 2, or the dimensions differ.
    PlanError
        When Assumption 3 fails (no dimension of Ŝ or T̂ clear of every obstacle), no eligible
        dimension exists for an obstacle, or no combination of detours keeps the tube clear.
    """
    task = as_task(spec, system)
    spec, options = _planned(task.spec, rule, options)
    system = task.system
    key = (Problem.of(spec), options, system)
    plan = _PLANS.get(key) if cache else None
    if plan is None:
        plan = _plan_with_moving(spec, options, system)
        if cache:
            _PLANS.put(key, plan)
    # The plan of an equal task that differs only in what planning does not read: stated for
    # this spec (its disturbance and controller settings travel with the plan to later stages).
    return plan if plan.spec == spec else dataclasses.replace(plan, spec=spec)


def _planned(spec: Spec, rule: str | None, options: PlanOptions | None) -> tuple[Spec, PlanOptions]:
    """(spec, options) of a planning call: the options (default: the spec's) with ``rule``
    resolved, and the spec stating them (all but the rule, which stays the call's)."""
    stated = PlanOptions.of(spec)
    if options is None:
        options = stated
    elif dataclasses.replace(options, rule=stated.rule) != stated:
        spec = spec_with(spec, plan=dataclasses.replace(options, rule=stated.rule))
    return spec, options if not rule or rule == options.rule else dataclasses.replace(options, rule=rule)


def _plan_key(spec: Spec, rule: str, system: ControlAffineSystem) -> tuple:
    """The memo key of a plan: the problem, what planning reads of the options (``rule``
    resolved) and the system; a plan does not depend on the rest of the spec (the disturbance,
    the controller settings, the name, the tube's kind, mode and the minimum-effort program's
    options)."""
    return (Problem.of(spec), PlanOptions.of(spec, rule=rule), system)


def plan_for_kind(
    spec: Spec | Task,
    kind: str | None = None,
    *,
    rule: str | None = None,
    system: ControlAffineSystem | None = None,
    options: PlanOptions | None = None,
) -> Plan:
    """The plan a tube of ``kind`` is built on (:func:`plan_for`).

    The minimum-effort tube needs no detours: when the planner has none for the task, it is built
    on the bare plan (:func:`stt_sym.plan.detours.bare_plan`) and keeps clear of every obstacle by
    its own program; the detour tubes get the planner's PlanError. Kind ``auto`` takes the bare
    plan too (:func:`resolve_kind` then builds the minimum-effort tube on it). ``kind`` defaults
    to the spec's tube kind; ``options`` as for :func:`plan_for`.
    """
    task = as_task(spec, system)
    system = task.system
    try:
        return plan_for(task, rule=rule, options=options)
    except PlanError as exc:
        if (kind or TubeOptions.of(task).kind) not in ("optimal", "auto"):
            if exc.suggests_optimal:
                raise
            raise PlanError(
                f"{exc}; --tube optimal needs no detour plan and may still find a tube", suggests_optimal=True
            ) from None
        spec, options = _planned(task.spec, rule, options)
        return bare_plan(spec, options, system, str(exc))


def _plan_with_moving(spec: Spec, options: PlanOptions, system: ControlAffineSystem) -> Plan:
    """The detour plan; for moving obstacles the detours may hold clear of the box an obstacle
    sweeps over the run. When they cannot, the plan covers the static obstacles only and records the
    moving ones as ``unplanned`` (a tube that handles them, ``optimal``, may still be built)."""
    try:
        return _search_plan(spec, options, system)
    except PlanError:
        if not spec.has_moving_obstacles:
            raise
    keep = [j for j, u in enumerate(spec.unsafe) if not u.moving]
    moving = tuple(j for j, u in enumerate(spec.unsafe) if u.moving)
    sides = tuple(options.sides[j] for j in keep) if options.sides else options.sides
    static_options = dataclasses.replace(options, sides=sides)
    static = spec_with(spec, plan=static_options, unsafe=tuple(spec.unsafe[j] for j in keep))
    return reindexed(_search_plan(static, static_options, system), spec, keep, moving, options)


def _search_plan(spec: Spec, options: PlanOptions, system: ControlAffineSystem) -> Plan:
    failures: list[PlanError] = []
    best_gap = -np.inf
    for candidate, hit in detour_candidates(spec, options, system, failures):
        best_gap = max(best_gap, candidate.clearance)
        if options.rule == "paper":
            return candidate  # the paper's rule, reproduced as stated (it is not certified)
        if not hit:
            if grid_proves_clearance(candidate):
                return candidate  # the grid values and the tube's speed bound prove it clear
            # The search grid can step over a fast bend: the sound certifier decides.
            hit = _uncertified_obstacles(candidate)
            if not hit:
                return candidate
        failures.append(
            PlanError(
                "no combination of detours keeps the tube clear of "
                + ", ".join(f"U{j + 1}" for j in hit)
                + f" (best clearance {best_gap:.3g}); expected obstacles the tube can pass one at a time"
            )
        )
    raise failures[-1] if failures else PlanError("no avoidance plan found")


def _uncertified_obstacles(plan: Plan) -> list[int]:
    """Obstacles the combined closed-form tube of ``plan`` is not proven to avoid ([] if none)."""
    cert = certify(ClosedFormTube(plan), system=plan.system)
    if cert.certified:
        return []
    hit = [int(k[1:]) - 1 for k in cert.extras.get("intersected", {})]
    return hit or list(range(len(plan.spec.unsafe)))


def route_alternatives(spec: Spec, plan: Plan, *, system: ControlAffineSystem | None = None):
    """Yield (label, plan): ``plan``, then every distinct plan that forces the side of each
    obstacle it detours (L or U; the planner still picks the dimension). Lazy: an alternative is
    planned only when asked for, and plans that find no certified route are skipped."""
    yield "planner's route", plan
    system = system or plan.system
    detoured = sorted({j for d in plan.detours for j in d.obstacles})

    def key(p):
        return tuple((d.dim, d.side, d.obstacles) for d in p.detours)

    seen = {key(plan)}
    for sides in itertools.product("LU", repeat=len(detoured)):
        forced = ["auto"] * len(spec.unsafe)
        for j, side in zip(detoured, sides):
            forced[j] = side
        try:
            other = plan_for(
                spec, options=dataclasses.replace(plan.options, sides=tuple(forced)), system=system
            )
        except PlanError:
            continue
        if key(other) not in seen:
            seen.add(key(other))
            yield ", ".join(f"U{j + 1}:{side}" for j, side in zip(detoured, sides)), other


# --- the minimum-effort tube -------------------------------------------------------------------


def _planner_routes(plan: Plan):
    """Centres of the planner's certified closed-form routes (the plan, then every forced side)."""

    def centre(p):
        smp = ClosedFormTube(p).sample(np.linspace(0.0, p.spec.t_c, 801))
        return 0.5 * (smp.lower + smp.upper)

    # Lazily: each alternative is planned only when the routes before it failed.
    for label, p in route_alternatives(plan.spec, plan):
        yield label, centre(p)


def optimal_tube(
    plan: Plan,
    *,
    segments: int | None = None,
    warm_start: OptimalTube | CentreSpline | None = None,
    progress: Callable[[str], None] | None = None,
    use_cache: bool = True,
    min_half_width: float | tuple[float, ...] | None = None,
    options: TubeOptions | None = None,
) -> OptimalTube:
    """Synthesise and certify the minimum-effort tube of a plan's task (:mod:`stt_sym.tubes.optimal`).

    Parameters
    ----------
    plan : Plan
        The task's avoidance plan: its width, its system and, as fallback routes, its detours.
    segments : int, optional
        Spline segments K (default: from the route length).
    warm_start : OptimalTube or CentreSpline, optional
        A previous solution (e.g. of a slightly changed task): tried first as the initial guess.
    progress : callable(str), optional
        Receives one line per candidate route when the search goes beyond the first; by default
        such lines go to stderr once the search has taken more than a second.
    use_cache : bool
        Reuse the result of an identical earlier call (same problem, plan and tube options,
        system, detours and segments: :func:`_optimal_key`); the synthesis is deterministic, so
        the cached tube is the one a fresh call would build.
    min_half_width : float or tuple of float, optional
        The least half-width r_min (one number or one per dimension), e.g. from a sampled-data
        certificate: replaces ``min_half_width`` of the tube options (so it is part of the cache
        key, and the tube's plan states it). Not for ``tube.width = "constant"``.
    options : TubeOptions, optional
        The tube options (default: the plan's spec's); the tube's plan states them.

    Raises
    ------
    SpecError
        When ``min_half_width`` is not a valid least half-width for the task (at most w/2).
    PlanError
        When no candidate is certified: one line with why each route failed (the QP's status,
        or the certificate's failed conditions and the obstacles they name), or when
        ``tube.max_speed`` is too low to reach T̂ by t_c at all.
    """
    if min_half_width is not None:
        options = options if options is not None else TubeOptions.of(plan.spec)
        options = dataclasses.replace(options, min_half_width=min_half_width)
    plan, options = _stated(plan, options)
    key = _optimal_key(plan, options, segments)
    if use_cache and warm_start is None:
        hit = _OPTIMAL.get(key)
        if hit is not None:
            return OptimalTube(plan, *hit, options)
    need = required_speed(plan, options)
    if need > options.max_speed:
        raise PlanError(
            f"tube.max_speed={options.max_speed:g}: the optimal tube cannot reach T̂ by "
            f"t_c={plan.spec.t_c:g} s; expected at least {need:.4g} (the largest distance per "
            "dimension over t_c)"
        )
    best = _search_optimal(plan, options, segments, warm_start, progress or _stderr_after(1.0))
    if use_cache:
        _OPTIMAL.put(key, best)
    return OptimalTube(plan, *best, options)


def _stated(plan: Plan, options: TubeOptions | None) -> tuple[Plan, TubeOptions]:
    """(plan, options) of a tube: the options (default: the plan's spec's), and the plan with
    its spec stating them (checked as a task file's tube options are)."""
    if options is None:
        return plan, TubeOptions.of(plan.spec)
    spec = spec_with(plan.spec, tube=options)
    return (plan if spec is plan.spec else dataclasses.replace(plan, spec=spec)), TubeOptions.of(spec)


def _optimal_key(plan: Plan, options: TubeOptions, segments: int | None) -> tuple:
    """The memo key of a minimum-effort tube: what its program reads, the problem, the plan's
    options, the tube options, the system (and the model's name, which picks the position plane
    of the route search), the plan's detours (its fallback routes) and the segments; not the rest
    of the spec (the disturbance, the law, the name)."""
    problem = Problem.of(plan.spec)
    model = plan.spec.system.model
    return (problem, plan.options, options, plan.system, model, plan.detours, plan.unplanned, segments)


def _stderr_after(seconds: float) -> Callable[[str], None]:
    """A progress sink that prints to stderr once ``seconds`` have passed since it was made."""
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if time.perf_counter() - t0 > seconds:
            print(f"optimal tube: {msg}", file=sys.stderr)

    return say


#: Timings of the route guess for moving obstacles: progress (t/t_c)^timing, ahead of or behind
#: the constant-speed schedule.
_TIMINGS = ((0.6, "early"), (1.6, "late"), (0.4, "earlier"), (2.5, "later"))


def _optimal_candidates(plan: Plan, options: TubeOptions, segments, warm_start, failures: list[str]):
    """(label, K, initial control points, initial radii, fallback, final) of every route worth a
    QP, the cheapest first.

    The planner's routes are fallbacks: tried only while no other route is certified. ``final``:
    once certified, no later route can beat this one (the caller's warm start; the shortest
    centre path when the visibility route is exact: static boxes only)."""
    if warm_start is not None:
        c = warm_start.centre if isinstance(warm_start, OptimalTube) else warm_start
        if c.radii.shape == c.points.shape and c.points.shape[1] == plan.spec.n:
            yield "warm start", c.segments, c.points, c.radii, False, True
    route, why = shortest_route(plan, options=options)
    if why is not None:
        failures.append(why)
    # The visibility route is the shortest one only among static boxes (balls enter as boxes).
    exact = all(u.is_box and not u.moving for u in plan.spec.unsafe)
    if route is not None:
        yield "shortest centre path", *route_guess(plan, route, segments, options=options), None, False, exact
    if route is not None and plan.spec.has_moving_obstacles:
        # A space-time search along the route: pass each moving obstacle before or after it crosses.
        for timing, when in _TIMINGS:
            guess = route_guess(plan, route, segments, timing, options)
            yield f"shortest centre path, {when}", *guess, None, False, False
    if any(not u.is_box and not u.moving for u in plan.spec.unsafe):
        # Balls as their bounding boxes may close a gap the balls leave open: the route among the
        # boxes only, bent around the balls by their tangent half-spaces.
        direct, _ = shortest_route(plan, balls=False, options=options)
        if direct is not None:
            guess = route_guess(plan, direct, segments, options=options)
            yield "route between the balls", *guess, None, False, False
    for label, centre in _planner_routes(plan):
        yield label, *route_guess(plan, centre, segments, options=options), None, True, False


def _search_optimal(plan: Plan, options: TubeOptions, segments, warm_start, say: Callable[[str], None]):
    """(centre, certificate) of the cheapest certified candidate; PlanError naming every failure."""
    failures: list[str] = []
    best = None
    candidates = _optimal_candidates(plan, options, segments, warm_start, failures)
    for k, (label, K, Q0, R0, fallback, final) in enumerate(candidates):
        if fallback and best is not None:
            break
        if k:
            say(f"route {k + 1} ({label})")
        centre, status = fit_centre(plan, K, Q0, label, R0, options)
        if centre is None:
            failures.append(f"{label}: QP {status}")
            continue
        cert = certify(OptimalTube(plan, centre, options=options), system=plan.system)
        if not cert.certified:
            bad = [c for c in cert.conditions if not c.holds]
            failures.append(f"{label}: " + "; ".join(f"{c.name} {c.detail}".strip() for c in bad))
            continue
        if best is None or centre.effort < best[0].effort:
            best = (centre, cert)
        if final:
            break  # certified on the cheapest route (or the caller's): no other route can beat it
    if best is None:
        raise PlanError(
            "tube.kind='optimal': no certified minimum-effort tube ("
            + " | ".join(failures or ["no route found"])
            + ")"
            + "".join(f"; {s}" for s in moving_suspects(plan.spec))
            + "; expected a task whose obstacles leave room for the tube"
        )
    return best


def moving_suspects(spec) -> list[str]:
    """Moving obstacles that meet S after t = 0 (while the tube leaves it) or T after t_c (where
    the tube must stay until the run's end), with the first such time on a grid of 1000 cells per
    window: the obstacles a refusal names, since no route's QP can (each fails on all of them)."""
    out = []
    windows = (("S", spec.initial, 0.0, spec.t_c, "while the tube leaves it"),)
    windows += (("T", spec.target, spec.t_c, spec.t_end, "where the tube must stay until the run's end"),)
    for j, u in enumerate(spec.unsafe):
        if not u.moving:
            continue
        for name, box, a, b, why in windows:
            ts = np.linspace(a, b, 1001)
            gap = u.separation(np.tile(box.lo, (1000, 1)), np.tile(box.hi, (1000, 1)), ts[:-1], ts[1:])
            hit = np.flatnonzero(gap <= 0.0)
            if hit.size:
                out.append(f"U{j + 1} meets {name} from t ≈ {ts[hit[0]]:.3g} s, {why}")
    return out


def build_tube(
    plan: Plan,
    kind: str | None = None,
    *,
    mode: str | None = None,
    cache: bool = True,
    options: TubeOptions | None = None,
) -> Tube:
    """The tube of ``kind`` (default: that of the tube ``options``) on an avoidance plan.

    ``options``: what the tube reads beyond the plan (default: the plan's spec's,
    ``TubeOptions.of(plan.spec)``); the tube's plan states them. The detour tubes (smooth,
    closed-form, circumvent) follow from the plan directly; the minimum-effort tube is searched
    and certified (:func:`optimal_tube`). Memoised per process by (plan, kind, mode, options)
    unless ``cache`` is False (e.g. to time the build).
    """
    plan, options = _stated(plan, options)
    kind = resolve_kind(plan, kind, options)
    if not cache:
        return _new_tube(plan, kind, mode, options, cache=False)
    key = (plan, kind, mode, options)
    tube = _TUBES.get(key)
    if tube is None:
        tube = _TUBES.put(key, _new_tube(plan, kind, mode, options))
    return tube


def resolve_kind(plan: Plan, kind: str | None = None, options: TubeOptions | None = None) -> str:
    """The tube kind built on ``plan``: ``kind``, else that of the tube ``options`` (default: the
    plan's spec's); ``auto`` is the smooth tube on a plan whose detours clear every obstacle and
    the minimum-effort tube on a plan that leaves some unplanned (no detour plan, or moving
    obstacles no hold of a detour clears)."""
    kind = kind or (options if options is not None else TubeOptions.of(plan.spec)).kind
    if kind == "auto":
        return "optimal" if plan.unplanned else "smooth"
    return kind


def _new_tube(plan: Plan, kind: str, mode: str | None, options: TubeOptions, cache: bool = True) -> Tube:
    if kind == "optimal":
        return optimal_tube(plan, use_cache=cache, options=options)
    if kind not in TUBE_KINDS:
        raise SpecError(f"tube.kind={kind!r}: expected one of {', '.join(map(repr, TUBE_KINDS))}")
    if plan.unplanned and plan.why:
        raise PlanError(plan.why)
    if plan.unplanned:
        names = ", ".join(f"U{j + 1}" for j in plan.unplanned)
        raise PlanError(
            f"tube.kind={kind!r}: {names} moves where no hold of a detour clears the box it sweeps; "
            "expected --tube optimal, which times its passage of moving obstacles",
            suggests_optimal=True,
        )
    return detour_tube(plan, kind, mode=mode, options=options)
