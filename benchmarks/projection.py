"""
The action correction against the solver it runs on, as ratios measured in one run (issue 9's targets).

For each problem: the median and 99th percentile of ``qp_correction`` per call, and the median of a raw
``daqp.solve`` call on the same problem (the unit rows and bounds built beforehand), timed call by call and
interleaved so that other load on the machine hits both alike. Also the no-correction fast path, the paper's
closed form, and the memory of many infeasible corrections (tracemalloc).

Run with ``python benchmarks/projection.py`` (alone: the machine is noisy).
"""

import argparse
import time
import tracemalloc
from collections.abc import Callable
from typing import NamedTuple

import daqp
import numpy as np

from sb3_safety_layer.projection import dalal_correction, qp_correction


class Problem(NamedTuple):
    """One correction problem: mu (d,), c (K,), g (K, d), the box."""

    mu: np.ndarray
    c: np.ndarray
    g: np.ndarray
    low: np.ndarray
    high: np.ndarray


def ball_problem(x: np.ndarray, step: float = 0.0981) -> Problem:
    """
    The Ball-nD safety band ``0.1 <= x_j + step * a_j <= 0.9`` as ``c + g a <= 0``, with the box [-1, 1].

    :param x: the ball position (d,)
    :param step: the displacement per unit action
    :return: the problem, with an action pushing towards +1 on every axis
    """
    d = len(x)
    eye = step * np.eye(d)
    return Problem(np.full(d, 0.9), np.concatenate([0.1 - x, x - 0.9]), np.concatenate([-eye, eye]), -np.ones(d), np.ones(d))


def vertex_problem(k: int, d: int, seed: int = 0) -> Problem:
    """
    A random feasible problem whose solution is a known point a0 with min(k, d) active constraints.

    :param k: the number of constraints K
    :param d: the action dimension
    :param seed: the random seed
    :return: the problem
    """
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(k, d))
    g *= 0.3 / np.linalg.norm(g, axis=1, keepdims=True)
    a0 = rng.uniform(-0.5, 0.5, size=d)
    weight = np.zeros(k)
    weight[: min(k, d)] = rng.uniform(0.1, 0.5, size=min(k, d))
    c = -(g @ a0) - np.where(weight > 0, 0.0, rng.uniform(0.1, 0.5, size=k))
    return Problem(a0 + weight @ g, c, g, -np.ones(d), np.ones(d))  # KKT at a0 with λ = weight


def infeasible_problem(k: int, d: int, seed: int = 0) -> Problem:
    """
    A random infeasible problem: half of the K rows come in opposite pairs ``g a <= -0.1 ‖g‖``, ``-g a <= -0.1 ‖g‖``.

    :param k: the number of constraints K
    :param d: the action dimension
    :param seed: the random seed
    :return: the problem
    """
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(k, d))
    c = -(g @ rng.uniform(-0.5, 0.5, size=d)) - rng.uniform(0.0, 0.3, size=k)
    half = k // 2
    g[half : 2 * half] = -g[:half]
    c[: 2 * half] = 0.1 * np.linalg.norm(g[: 2 * half], axis=1)
    return Problem(3.0 * rng.normal(size=d), c, g, -np.ones(d), np.ones(d))


def raw_call(p: Problem) -> Callable[[], object]:
    """
    :param p: the problem
    :return: the bare ``daqp.solve`` call on its unit rows, every array built beforehand
    """
    norm = np.linalg.norm(p.g, axis=1)
    hessian, f, rows = np.eye(len(p.mu)), -p.mu, p.g / norm[:, None]
    upper = np.concatenate([p.high, -p.c / norm])
    lower = np.concatenate([p.low, np.full(len(p.c), -np.inf)])
    return lambda: daqp.solve(hessian, f, rows, upper, lower)


def workspace_call(p: Problem) -> Callable[[], object]:
    """
    :param p: the problem
    :return: the bare update and solve of a reused ``daqp.Model`` on its rows (what ``qp_correction`` calls)
    """
    d, k = len(p.mu), len(p.c)
    model, sense, f = daqp.Model(), np.zeros(d + k, dtype=np.intc), -p.mu
    upper, lower = np.concatenate([p.high, -p.c]), np.concatenate([p.low, np.full(k, -np.inf)])
    model.setup(np.eye(d), f, p.g, upper, lower)

    def call() -> object:
        model.update(f=f, A=p.g, bupper=upper, blower=lower, sense=sense)
        return model.solve()

    return call


def assembled_call(p: Problem) -> Callable[[], object]:
    """
    :param p: the problem
    :return: the least a caller does from (mu, c, g, box) to a daqp answer: unit rows, bounds, the call
    """
    hessian, lower_rows = np.eye(len(p.mu)), np.full(len(p.c), -np.inf)

    def call() -> object:
        inv_norm = 1.0 / np.sqrt((p.g * p.g).sum(axis=1))
        upper = np.concatenate((p.high, -p.c * inv_norm))
        return daqp.solve(hessian, -p.mu, p.g * inv_norm[:, None], upper, np.concatenate((p.low, lower_rows)))

    return call


def per_call_us(calls: list[Callable[[], object]], number: int) -> list[np.ndarray]:
    """
    Time each call ``number`` times, the calls interleaved.

    :param calls: the calls to time
    :param number: the number of timed calls of each
    :return: µs of each timed call, one array per call
    """
    times = np.zeros((len(calls), number))
    for fn in calls:  # warm up
        fn()
    clock = time.perf_counter_ns
    for j in range(number):
        for i, fn in enumerate(calls):
            start = clock()
            fn()
            times[i, j] = clock() - start
    return list(times / 1e3)


class Row(NamedTuple):
    """One line of the table."""

    name: str
    ours: float  # µs
    p99: float  # µs
    raw: float  # µs
    assembled: float  # µs
    workspace: float  # µs
    ratio: float
    target: str
    passed: bool


def correction_row(name: str, p: Problem, number: int, median_target: float, p99_target: float | None) -> Row:
    """
    :return: the row of a correcting problem: our median and p99 against the raw median
    """
    result = qp_correction(p.mu, p.c, p.g, p.low, p.high)
    assert not result.infeasible and not np.array_equal(result.action, p.mu), name
    calls = [lambda: qp_correction(p.mu, p.c, p.g, p.low, p.high), raw_call(p), assembled_call(p), workspace_call(p)]
    ours, raw, assembled, workspace = per_call_us(calls, number)
    median, p99, raw_median = float(np.median(ours)), float(np.percentile(ours, 99)), float(np.median(raw))
    target = f"median <= {median_target:g}x" + (f", p99 <= {p99_target:g}x" if p99_target else "")
    passed = median <= median_target * raw_median and (p99_target is None or p99 <= p99_target * raw_median)
    medians = float(np.median(assembled)), float(np.median(workspace))
    return Row(name, median, p99, raw_median, *medians, median / raw_median, target, passed)


def infeasible_row(name: str, p: Problem, feasible: Problem, number: int, target: float) -> Row:
    """
    :return: the row of an infeasible problem: our median against the raw median of a feasible one of its size
    """
    assert qp_correction(p.mu, p.c, p.g, p.low, p.high).infeasible, name
    ours, raw = per_call_us([lambda: qp_correction(p.mu, p.c, p.g, p.low, p.high), raw_call(feasible)], number)
    median, raw_median = float(np.median(ours)), float(np.median(raw))
    ratio = median / raw_median
    p99 = float(np.percentile(ours, 99))
    return Row(name, median, p99, raw_median, np.nan, np.nan, ratio, f"<= {target:g}x raw feasible", ratio <= target)


def fast_path_row(number: int) -> Row:
    """:return: the row of the no-correction fast path (a feasible action in the box, Ball-3D)"""
    p = ball_problem(np.full(3, 0.5))
    mu = np.zeros(3)
    (ours,) = per_call_us([lambda: qp_correction(mu, p.c, p.g, p.low, p.high)], number)
    median = float(np.median(ours))
    p99 = float(np.percentile(ours, 99))
    return Row("fast path: feasible, K=6 d=3", median, p99, np.nan, np.nan, np.nan, np.nan, "<= 3 µs", median <= 3.0)


def dalal_row(number: int) -> Row:
    """:return: the row of the paper's closed form, for reference"""
    p = ball_problem(np.full(3, 0.85))
    (ours,) = per_call_us([lambda: dalal_correction(p.mu, p.c, p.g)], number)
    return Row("dalal_correction, K=6 d=3", float(np.median(ours)), float(np.percentile(ours, 99)), *[np.nan] * 4, "-", True)


def infeasible_memory_kib(p: Problem, calls: int) -> tuple[float, float]:
    """
    :param p: an infeasible problem
    :param calls: the number of corrections
    :return: the tracemalloc peak of one correction and the memory still held after ``calls`` of them, KiB
    """
    qp_correction(p.mu, p.c, p.g, p.low, p.high)
    tracemalloc.start()
    qp_correction(p.mu, p.c, p.g, p.low, p.high)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.reset_peak()
    held_before = tracemalloc.get_traced_memory()[0]
    for _ in range(calls):
        qp_correction(p.mu, p.c, p.g, p.low, p.high)
    held_after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return peak / 1024, (held_after - held_before) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--number", type=int, default=3000, help="timed calls per problem")
    number = parser.parse_args().number
    rows = [
        fast_path_row(number),
        dalal_row(number),
        correction_row("correcting, K=2 d=1 (Ball-1D)", ball_problem(np.array([0.85])), number, 2, 10),
        correction_row("correcting, K=6 d=3 (Ball-3D, 3 active)", ball_problem(np.full(3, 0.85)), number, 2, 10),
        correction_row("correcting, K=4 d=2 (vertex)", vertex_problem(4, 2), number, 2, 10),
        correction_row("correcting, K=8 d=3 (vertex)", vertex_problem(8, 3), number, 2, 10),
        correction_row("correcting, K=40 d=2 (Spaceship horizon)", vertex_problem(40, 2), number, 3, None),
        correction_row("correcting, K=80 d=2 (Arena horizon)", vertex_problem(80, 2), number, 3, None),
        correction_row("correcting, K=80 d=6", vertex_problem(80, 6), number, 3, None),
        correction_row("correcting, K=80 d=17", vertex_problem(80, 17), number, 3, None),
    ]
    for d in (2, 3, 6):
        rows.append(infeasible_row(f"infeasible, K=80 d={d}", infeasible_problem(80, d), vertex_problem(80, d), number, 50))
    print("raw: the bare daqp.solve call, its arrays built beforehand; +build: the least a caller does from (mu, c, g, box)")
    print("wksp: the bare update and solve of a reused daqp.Model (what qp_correction calls), its arrays built beforehand")
    print(f"{'problem':<42} {'ours µs':>8} {'p99 µs':>8} {'raw µs':>7} {'+build':>7} {'wksp':>6} {'ratio':>6}  target (x raw)")
    for row in rows:
        verdict = "ok" if row.passed else "MISSED"
        times = f"{row.ours:8.1f} {row.p99:8.1f} {row.raw:7.1f} {row.assembled:7.1f} {row.workspace:6.1f}"
        print(f"{row.name:<42} {times} {row.ratio:6.2f}  {row.target} {verdict}")
    for d in (2, 6):
        peak, held = infeasible_memory_kib(infeasible_problem(80, d), 2000)
        print(f"infeasible K=80 d={d}: peak {peak:.1f} KiB per correction, {held:+.1f} KiB held after 2000 more (flat)")


if __name__ == "__main__":
    main()
