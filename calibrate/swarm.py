"""The paper's population methods: PSO, GA, QPSO and SA-PSO.

All share the contract of :mod:`calibrate.solver_base` and evaluate the whole
swarm or population in one vectorised call per iteration
(:meth:`calibrate.problem.Problem.swarm_cost`).

Search space
------------
``space="whitened"`` (the default) searches in coordinates ``u`` with
``x = x0 + V S^-1 u`` where ``J0 = U S V^T`` is the scaled Jacobian at the
start (nominal): a unit step along any axis moves the residual by about
1 mm, so the cost is close to isotropic and the swarms' fixed coefficients
work on every parameter alike.  The box is ``|u_i| <= 2 |r0|`` (``r0`` the
nominal residuals), which contains every point the linearised model rates
better than nominal: ``|r0 + U u| <= |r0|`` is the ball ``|u + c| <= |c|``,
``c = U^T r0``, whose coordinates reach ``2 |c|``.  (A box of ``|r0|`` cut
that ball: with the optimum near its face, a swarm could stall on the face,
every particle's velocity zeroed there.)  A point outside ``bounds`` (deg,
mm) is penalised (clipping it would leave flat plateaus that trap the
swarm).  ``space="physical"`` searches directly in ``bounds``.
Particle 0 starts at nominal, as in the paper.

Stopping rule
-------------
Every method runs its schedule (the paper's iteration count and the
coefficients that change over it) and checks the optimality gap of its best
point (:func:`calibrate.solver_base.optimality_gap`, the convergence test's
own figure) :data:`CHECKS_PER_SCHEDULE` times over the schedule (when the
best has improved since the last check): below :data:`STOP_GAP` it stops,
early or not.  A run whose schedule ends above it goes on at the schedule's
final coefficients, up to :data:`BUDGET_FACTOR` times its iterations.  The gap only decides when to
stop: no step is taken along it (no polish).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calibrate.problem import Problem
from calibrate.solver_base import (
    CONVERGENCE_TOL,
    Callback,
    SolverResult,
    finish_result,
    optimality_gap,
)

#: the stopping rule: a swarm stops once the optimality gap of its best point is
#: below this, a tenth of the convergence test's tolerance (so a stopped run
#: passes the test with a margin, not on its edge)
STOP_GAP = CONVERGENCE_TOL / 10
#: a run that has not met :data:`STOP_GAP` when its schedule ends goes on with
#: the schedule's final coefficients, up to this many times its iterations
BUDGET_FACTOR = 3
#: the gap of the best point is checked this many times over the schedule (a
#: check, one Gauss-Newton model of one point, takes about as long as one or two
#: iterations of a swarm, whatever its size: the call overhead dominates)
CHECKS_PER_SCHEDULE = 10
#: half-width of the whitened search box in units of the nominal residual norm
#: (module docstring; 1.0 before: a box that cut that ball, on whose face PSO and SA-PSO could stall)
WHITENED_BOX = 2.0


@dataclass(frozen=True)
class _Space:
    x0: np.ndarray
    basis: np.ndarray  # (k, k): x = x0 + u @ basis.T
    lo: np.ndarray  # u box
    hi: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray

    def to_x(self, u: np.ndarray) -> np.ndarray:
        return self.x0 + u @ self.basis.T

    def penalty(self, x: np.ndarray) -> np.ndarray:
        """1e6 per (deg or mm)^2 outside ``bounds``: keeps the search inside
        the box without the flat plateaus that clipping would create."""
        excess = np.maximum(x - self.x_hi, 0.0) + np.maximum(self.x_lo - x, 0.0)
        return 1e6 * np.sum(excess * excess, axis=-1)


def _space(problem: Problem, bounds, space: str, start=None) -> _Space:
    x_lo, x_hi = (np.asarray(b, float) for b in bounds)
    x0 = np.clip(problem.x_of(problem.base) if start is None else np.asarray(start, float), x_lo, x_hi)
    k = len(x0)
    if space == "physical":
        return _Space(x0, np.eye(k), x_lo - x0, x_hi - x0, x_lo, x_hi)
    if space != "whitened":
        raise ValueError(f"space must be 'whitened' or 'physical', not {space!r}")
    jac = problem.jacobian(x0)
    _, s, vt = np.linalg.svd(jac, full_matrices=False)
    basis = vt.T / s
    r0 = float(np.linalg.norm(problem.residuals(x0)))
    half = np.full(k, WHITENED_BOX * max(r0, 1e-3))
    return _Space(x0, basis, -half, half, x_lo, x_hi)


@dataclass(frozen=True)
class _StopRule:
    """How long a swarm runs: its schedule of ``iterations``, stopped as soon as
    the best point's optimality gap is below ``gap_tol`` (checked every
    ``check_every`` iterations), else continued up to ``max_iterations``.
    ``gap_tol=None`` runs exactly ``iterations`` (the paper's fixed count)."""

    iterations: int
    max_iterations: int
    gap_tol: float | None

    @property
    def check_every(self) -> int:
        return gap_check_interval(self.iterations)

    def why(self, done: int, gap: float | None) -> str:
        if gap is not None:
            return f" (stopped: optimality gap {gap:.2e} below {self.gap_tol:g})"
        if self.gap_tol is not None and done >= self.max_iterations:
            return f" (budget of {self.max_iterations} spent, schedule {self.iterations})"
        return ""


def gap_check_interval(iterations: int) -> int:
    """Iterations between two checks of the gap for a schedule of ``iterations``:
    :data:`CHECKS_PER_SCHEDULE` checks over it."""
    return max(1, -(-iterations // CHECKS_PER_SCHEDULE))


def _stop_rule(iterations: int, max_iterations: int | None, gap_tol: float | None) -> _StopRule:
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, not {iterations}")
    if max_iterations is None:
        max_iterations = iterations if gap_tol is None else BUDGET_FACTOR * iterations
    if max_iterations < iterations:
        raise ValueError(f"max_iterations ({max_iterations}) must be >= iterations ({iterations})")
    if gap_tol is not None and not gap_tol > 0:
        raise ValueError(f"gap_tol must be > 0 or None, not {gap_tol}")
    return _StopRule(iterations, max_iterations, gap_tol)


class _Tracker:
    """Evaluations, best-ever point and history; calls the callback."""

    def __init__(self, problem: Problem, space: _Space, callback: Callback | None, stop: _StopRule):
        self.problem, self.space, self.callback, self.stop = problem, space, callback, stop
        self.evaluations = 0
        self.best_u: np.ndarray | None = None
        self.best_cost = np.inf
        self.history: list[float] = []
        self.start = time.perf_counter()
        self.checked_cost = np.inf  # best cost when the gap was last checked
        self.stopped_gap: float | None = None

    def cost(self, u: np.ndarray) -> np.ndarray:
        x = self.space.to_x(u)
        self.last_plain = self.problem.swarm_cost(x)  # without the bounds penalty
        c = self.last_plain + self.space.penalty(x)
        self.evaluations += len(u)
        i = int(np.argmin(c))
        if c[i] < self.best_cost:
            self.best_cost, self.best_u = float(c[i]), u[i].copy()
        return c

    def end_iteration(self, iteration: int) -> bool:
        """Record the iteration; ``True`` when the callback or the stopping rule ends the run."""
        self.history.append(self.best_cost)
        if self.callback is not None and self.callback(iteration, self.best_cost):
            return True
        stop, best = self.stop, self.best_u
        if (stop.gap_tol is None or best is None or iteration % stop.check_every
                or self.best_cost >= self.checked_cost):
            return False
        # one Gauss-Newton model of the best point: counted as 2k + 1 particles
        self.checked_cost = self.best_cost
        self.evaluations += 2 * len(best) + 1
        gap = optimality_gap(self.problem, self.space.to_x(best[None, :])[0])
        if gap < stop.gap_tol:
            self.stopped_gap = gap
            return True
        return False

    def result(self, iterations: int, name: str) -> SolverResult:
        best_u = self.best_u
        if best_u is None:
            raise RuntimeError("result() before any population was evaluated")
        hist = np.array(self.history)
        x = self.space.to_x(best_u[None, :])[0]
        sp = self.space
        # the whitened box is not a parameter's bound, but stopping on it is still stopping on a bound
        u_edge = np.abs(best_u) >= (1.0 - 1e-6) * np.maximum(np.abs(sp.hi), np.abs(sp.lo))
        on_u = bool(np.any(u_edge)) and not np.array_equal(sp.basis, np.eye(len(x)))
        out = SolverResult(
            x=x, cost=self.problem.cost(x), history=hist,
            evaluations=self.evaluations, iterations=iterations,
            elapsed_s=time.perf_counter() - self.start, converged=False,
            stop_message=f"{name}: {iterations} iterations{self.stop.why(iterations, self.stopped_gap)}"
                    + ("; best point on the whitened search box" if on_u else ""),
        )
        return finish_result(self.problem, out, (sp.x_lo, sp.x_hi))


def _init_swarm(rng, sp: _Space, n: int) -> np.ndarray:
    u = rng.uniform(sp.lo, sp.hi, (n, len(sp.lo)))
    u[0] = 0.0  # nominal
    return u


@dataclass(frozen=True)
class _PsoVariant:
    """What makes pso, qpso and sapso different runs of one loop (:func:`_pso_loop`).

    ``inertia(k)`` gives w per iteration; ``accept(k, worse_by)`` the
    Metropolis acceptance mask (SA-PSO); ``crossover`` the QPSO step;
    ``on_start(costs)`` sees the initial swarm's costs (without penalty).
    Past ``stop.iterations`` they are called with the schedule's last iteration.
    """

    name: str
    stop: _StopRule
    swarm_size: int
    space: str
    inertia: Callable[[int], float]
    accept: Callable[[int, np.ndarray], np.ndarray] | None = None
    crossover: bool = False
    on_start: Callable[[np.ndarray], None] | None = None
    x0: np.ndarray | None = None


def _pso_loop(problem: Problem, rng: np.random.Generator, bounds, callback: Callback | None,
              variant: _PsoVariant) -> SolverResult:
    """The PSO core shared by pso, qpso and sapso (Eq. 7-8), run as ``variant`` says."""
    stop, swarm_size, inertia, accept = variant.stop, variant.swarm_size, variant.inertia, variant.accept
    crossover, name = variant.crossover, variant.name
    sp = _space(problem, bounds, variant.space, variant.x0)
    tr = _Tracker(problem, sp, callback, stop)
    iterations = stop.max_iterations
    dim = len(sp.lo)
    vmax = 0.2 * (sp.hi - sp.lo)
    x = _init_swarm(rng, sp, swarm_size)
    v = rng.uniform(-vmax, vmax, x.shape) * 0.1
    f = tr.cost(x)
    if variant.on_start is not None:
        variant.on_start(tr.last_plain)
    pbest, pcost = x.copy(), f.copy()
    g = int(np.argmin(pcost))
    gbest, gcost = pbest[g].copy(), pcost[g]
    k = 0
    for k in range(1, iterations + 1):
        k_schedule = min(k, stop.iterations)
        w = inertia(k_schedule)
        if (k - 1) % 50 == 0:  # draw the random factors in blocks: fewer calls
            block = rng.random((min(50, iterations - k + 1), 2, swarm_size, dim))
        r1, r2 = block[(k - 1) % 50]
        v = w * v + 2.0 * r1 * (pbest - x) + 2.0 * r2 * (gbest - x)  # Eq. 8, c1 = c2 = 2
        v = np.clip(v, -vmax, vmax)
        x = x + v  # Eq. 7
        out = (x < sp.lo) | (x > sp.hi)
        x = np.clip(x, sp.lo, sp.hi)
        v[out] = 0.0
        batch = x
        if crossover:  # QPSO: quadratic crossover of the best and two other personal bests
            child = _quadratic_child(rng, pbest, pcost, sp)
            batch = np.vstack([x, child[None, :]])
        fb = tr.cost(batch)
        f = fb[:swarm_size]
        if crossover:
            worst = int(np.argmax(f))
            if fb[-1] < f[worst]:
                x[worst], f[worst], v[worst] = batch[-1], fb[-1], 0.0
        better = f < pcost
        if accept is not None:  # SA-PSO Step 3: accept a worse point with P = exp(-df/T)
            better |= accept(k_schedule, f - pcost)
        pbest[better], pcost[better] = x[better], f[better]
        g = int(np.argmin(pcost))
        if pcost[g] < gcost:
            gbest, gcost = pbest[g].copy(), pcost[g]
        elif accept is not None:  # SA-PSO Step 4: the global best may move to a worse p_i
            cand = int(rng.integers(swarm_size))
            if accept(k_schedule, np.array([pcost[cand] - gcost]))[0]:
                gbest, gcost = pbest[cand].copy(), pcost[cand]
        if tr.end_iteration(k):
            break
    return tr.result(k, name)


def _quadratic_child(rng, pbest, pcost, sp: _Space) -> np.ndarray:
    """Eq. 11 as intended: per coordinate, the vertex of the parabola through
    (a, f(a)), (b, f(b)), (c, f(c)); ``a`` the best, ``b, c`` two others."""
    ia = int(np.argmin(pcost))
    others = np.delete(np.arange(len(pcost)), ia)
    pick = rng.permutation(len(others))[:2]
    ib, ic = others[pick[0]], others[pick[1]]
    a, b, c = pbest[ia], pbest[ib], pbest[ic]
    fa, fb, fc = pcost[ia], pcost[ib], pcost[ic]
    num = (b * b - c * c) * fa + (c * c - a * a) * fb + (a * a - b * b) * fc
    den = (b - c) * fa + (c - a) * fb + (a - b) * fc
    scale = (np.abs(b - c) + np.abs(c - a) + np.abs(a - b)) * max(fa, fb, fc)
    ok = np.abs(den) > 1e-12 * np.maximum(scale, 1e-300)
    child = np.where(ok, 0.5 * num / np.where(ok, den, 1.0), a)
    return np.clip(child, sp.lo, sp.hi)


@dataclass(frozen=True, eq=False)
class SwarmOptions:
    """What every swarm method is told: its schedule, search space, warm start and stopping rule.

    ``iterations`` is the schedule; ``space`` "whitened" or "physical"; ``x0``
    (scaled units) a warm start; ``gap_tol`` and ``max_iterations`` the
    stopping rule (:func:`solve_pso`)."""

    iterations: int = 400
    space: str = "whitened"
    x0: np.ndarray | None = None
    gap_tol: float | None = STOP_GAP
    max_iterations: int | None = None


@dataclass(frozen=True, eq=False)
class PsoOptions(SwarmOptions):
    """PSO and QPSO: the swarm's size and the inertia's linear fall ``w_start`` -> ``w_end`` (Eq. 9)."""

    swarm_size: int = 40
    w_start: float = 1.0
    w_end: float = 0.5


@dataclass(frozen=True, eq=False)
class SapsoOptions(SwarmOptions):
    """SA-PSO: the swarm's size and the annealing schedule (Eq. 13-14, :func:`sapso_schedule`)."""

    iterations: int = 108
    swarm_size: int = 100
    w0: float = 1.0
    beta: float = 2.0
    anneal_n: float = 1.0
    cooling: float = 1e-6


@dataclass(frozen=True, eq=False)
class GaOptions(SwarmOptions):
    """The genetic algorithm: population, elite kept, crossover and mutation probabilities."""

    iterations: int = 800
    population: int = 16
    elite: int = 2
    crossover_rate: float = 0.9
    mutation_rate: float = 0.1


def solve_pso(problem: Problem, rng: np.random.Generator, bounds, callback: Callback | None = None,
              options: PsoOptions | None = None) -> SolverResult:
    """Particle swarm optimisation, Eq. 7-9: c1 = c2 = 2, w falls linearly 1.0 -> 0.5.

    ``x0`` (scaled units) replaces nominal as particle 0 and the centre of the
    whitened space (a warm start); the same for every swarm method.

    The stopping rule, the same for every swarm method: the run ends as soon
    as the optimality gap of the best point is below ``gap_tol`` (checked
    every :func:`gap_check_interval` iterations), else after ``iterations``
    (the schedule) and as many more at the schedule's final coefficients as
    it takes, up to ``max_iterations`` (default :data:`BUDGET_FACTOR` x
    ``iterations``).  ``gap_tol=None`` runs exactly ``iterations``."""
    o = options or PsoOptions()
    return _pso_loop(problem, rng, bounds, callback,
                     _PsoVariant("pso", _stop_of(o), o.swarm_size, o.space, _linear_inertia(o), x0=o.x0))


def solve_qpso(problem: Problem, rng: np.random.Generator, bounds, callback: Callback | None = None,
               options: PsoOptions | None = None) -> SolverResult:
    """PSO plus the quadratic crossover (Eq. 11): the offspring replaces the
    worst particle if better.  Stopping rule as :func:`solve_pso`."""
    o = options or PsoOptions()
    return _pso_loop(problem, rng, bounds, callback,
                     _PsoVariant("qpso", _stop_of(o), o.swarm_size, o.space, _linear_inertia(o), crossover=True,
                                 x0=o.x0))


def _stop_of(o: SwarmOptions) -> _StopRule:
    return _stop_rule(o.iterations, o.max_iterations, o.gap_tol)


def _linear_inertia(o: PsoOptions) -> Callable[[int], float]:
    def inertia(k):  # Eq. 9
        return (o.w_start - o.w_end) * (o.iterations - k) / o.iterations + o.w_end
    return inertia


def sapso_schedule(k, iterations: int, t0: float, cooling: float = 1e-6, anneal_n: float = 1.0,
                   w0: float = 1.0, beta: float = 2.0):
    """SA-PSO temperature (Eq. 13) and inertia (Eq. 14) at iteration(s) ``k``.

    ``alpha = cooling ** (1 / iterations ** (1 / anneal_n))`` so that
    ``T(iterations) = cooling * T0``: the schedule really cools.

    Returns
    -------
    (T, w) : floats or ndarrays like ``k``
    """
    alpha = cooling ** (1.0 / iterations ** (1.0 / anneal_n))
    temp = t0 * alpha ** (np.asarray(k, dtype=float) ** (1.0 / anneal_n))
    w = w0 * (1.0 - (t0 - temp) / (beta * t0))
    return temp, w


def solve_sapso(problem: Problem, rng: np.random.Generator, bounds, callback: Callback | None = None,
                options: SapsoOptions | None = None) -> SolverResult:
    """Simulated-annealing PSO, Eq. 12-14.

    ``T(k) = T0 * alpha ** (k ** (1/anneal_n))`` (Eq. 13) with ``alpha``
    chosen so that T falls by ``cooling`` over the schedule of ``iterations``
    (it really cools), ``T0`` the spread (std) of the initial swarm's costs;
    ``w = w0 * (1 - (T0 - T) / (beta * T0))`` (Eq. 14): 1.0 -> 0.5.
    Stopping rule as :func:`solve_pso` (past the schedule, T and w stay at
    their final values).
    """
    o = options or SapsoOptions()
    stop = _stop_of(o)
    state = {"t0": 1.0}

    def start(costs):
        finite = costs[np.isfinite(costs)]
        state["t0"] = float(np.std(finite)) if finite.size and np.std(finite) > 0 else 1.0

    def temperature(k):  # Eq. 13
        return sapso_schedule(k, o.iterations, state["t0"], o.cooling, o.anneal_n, o.w0, o.beta)[0]

    def inertia(k):  # Eq. 14
        return sapso_schedule(k, o.iterations, state["t0"], o.cooling, o.anneal_n, o.w0, o.beta)[1]

    def accept(k, worse_by):  # Eq. 12
        prob = np.exp(-np.maximum(worse_by, 0.0) / temperature(k))
        return (worse_by > 0) & (rng.random(worse_by.shape) < prob)

    return _pso_loop(problem, rng, bounds, callback,
                     _PsoVariant("sapso", stop, o.swarm_size, o.space, inertia, accept, on_start=start, x0=o.x0))


def solve_ga(problem: Problem, rng: np.random.Generator, bounds, callback: Callback | None = None,
             options: GaOptions | None = None) -> SolverResult:
    """Real-coded genetic algorithm.

    Tournament selection (size 2), blend crossover (BLX-0.5) with
    probability ``crossover_rate``, Gaussian mutation of each gene with
    probability ``mutation_rate`` whose width shrinks from 10% of the box to
    0.1% over the schedule of ``iterations`` generations (and stays there
    past it), and ``elite`` best individuals kept unchanged.  Stopping rule
    as :func:`solve_pso`.
    """
    o = options or GaOptions()
    population, elite, crossover_rate, mutation_rate = o.population, o.elite, o.crossover_rate, o.mutation_rate
    stop = _stop_of(o)
    sp = _space(problem, bounds, o.space, o.x0)
    tr = _Tracker(problem, sp, callback, stop)
    schedule, iterations = o.iterations, stop.max_iterations
    dim = len(sp.lo)
    width = sp.hi - sp.lo
    pop = _init_swarm(rng, sp, population)
    fit = tr.cost(pop)
    n_child = population - elite
    k = 0
    for k in range(1, iterations + 1):
        if (k - 1) % 50 == 0:  # random draws in blocks of 50 generations: fewer calls
            nb = min(50, iterations - k + 1)
            picks_b = rng.integers(population, size=(nb, 2, n_child, 2))
            lam_b = rng.uniform(-0.5, 1.5, (nb, n_child, dim))
            mix_b = rng.random((nb, n_child)) < crossover_rate
            mut_b = (rng.random((nb, n_child, dim)) < mutation_rate) * rng.normal(0.0, 1.0, (nb, n_child, dim))
        j = (k - 1) % 50
        order = np.argsort(fit)
        picks = picks_b[j]
        parents = np.where(fit[picks[..., 0]] < fit[picks[..., 1]], picks[..., 0], picks[..., 1])
        p1, p2 = pop[parents[0]], pop[parents[1]]
        child = np.where(mix_b[j][:, None], p1 + lam_b[j] * (p2 - p1), p1)
        sigma = width * 0.1 * (0.001 / 0.1) ** (min(k, schedule) / schedule)
        child = child + mut_b[j] * sigma
        child = np.clip(child, sp.lo, sp.hi)
        pop = np.vstack([pop[order[:elite]], child])
        fit = np.concatenate([fit[order[:elite]], tr.cost(child)])
        if tr.end_iteration(k):
            break
    return tr.result(k, "ga")


SWARM_SOLVERS: dict[str, Callable[..., SolverResult]] = {
    "pso": solve_pso, "ga": solve_ga, "qpso": solve_qpso, "sapso": solve_sapso,
}
"""Each swarm method by name: ``SWARM_SOLVERS[m](problem, rng, bounds, callback, swarm_options(m, ...))``."""

SWARM_OPTIONS: dict[str, type[SwarmOptions]] = {
    "pso": PsoOptions, "ga": GaOptions, "qpso": PsoOptions, "sapso": SapsoOptions,
}


def swarm_options(method: str, **settings) -> SwarmOptions:
    """The options record of swarm ``method`` from its settings by name (an unknown name is a TypeError)."""
    return SWARM_OPTIONS[method](**settings)
