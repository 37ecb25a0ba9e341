"""Maximum passing speed: the highest entry speed at which a strategy passes a manoeuvre.

Method (all speeds on the grid lo + k·resolution, in km/h):

1. Coarse scan: every speed lo, lo + coarse, …, hi is run (all at once, so they parallelise).
2. The *first passing band* is found: the lowest passing coarse speed p, then the first failing coarse speed
   f above it. Pass/fail is not monotonic in speed in general (a car can strike a cone at 60 km/h and pass at
   62 because the driver's timing changes); we answer the question "how fast can I go before it starts to
   fail", so everything above the first failure is ignored for the answer but reported
   (`passes_above`), so that a non-monotonic case is visible.
3. Bisection between the last passing coarse speed below f and f, down to `resolution`, assuming a single
   change of verdict inside that bracket.

Outcomes: `speed_kmh` is the highest passing speed of the first band; `censored` says every coarse speed from
p up to hi passed (so the true limit is ≥ hi); `speed_kmh is None` says nothing passed on the coarse grid.

The search is written as a generator (`speed_search`) that yields the speeds it needs and receives their
verdicts, so that `run_searches` can step many searches together and hand each round to a parallel pool.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Iterable
from dataclasses import dataclass, field

# Ranges of the passing-speed searches per course (km/h), used by the report and the driver-robustness sweep.
SEARCH_RANGES_KMH = {"slalom": (40.0, 110.0), "hdlc": (40.0, 140.0), "ldlc": (20.0, 80.0)}


@dataclass(frozen=True, kw_only=True)
class SearchSpec:
    lo_kmh: float
    hi_kmh: float
    coarse_kmh: float = 10.0
    resolution_kmh: float = 1.0

    def __post_init__(self) -> None:
        if not (0.0 < self.lo_kmh < self.hi_kmh):
            raise ValueError(f"SearchSpec: need 0 < lo_kmh < hi_kmh, got {self.lo_kmh}, {self.hi_kmh}")
        if not self.resolution_kmh > 0.0:
            raise ValueError("SearchSpec.resolution_kmh must be > 0")
        if self.coarse_kmh < self.resolution_kmh:
            raise ValueError("SearchSpec.coarse_kmh must be ≥ resolution_kmh")

    def grid(self, k: int) -> float:
        return round(self.lo_kmh + k * self.resolution_kmh, 6)

    def coarse_indices(self) -> list[int]:
        step = max(1, round(self.coarse_kmh / self.resolution_kmh))
        top = math.floor((self.hi_kmh - self.lo_kmh) / self.resolution_kmh + 1e-9)
        ks = list(range(0, top + 1, step))
        if ks[-1] != top:
            ks.append(top)
        return ks


@dataclass
class SearchResult:
    speed_kmh: float | None
    censored: bool
    first_fail_kmh: float | None
    passes_above: list[float] = field(default_factory=list)
    verdicts: dict[float, bool] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return len(self.verdicts)

    def describe(self) -> str:
        if self.speed_kmh is None:
            return "never passed"
        s = f"≥ {self.speed_kmh:g}" if self.censored else f"{self.speed_kmh:g}"
        if self.passes_above:
            s += f" (passes again at {', '.join(f'{v:g}' for v in self.passes_above)})"
        return s


Verdicts = dict[float, bool]


def speed_search(spec: SearchSpec) -> Generator[list[float], Verdicts, SearchResult]:
    """Coroutine: yields speed lists to evaluate, receives {speed: passed}, returns the `SearchResult`."""
    verdicts: dict[float, bool] = {}
    coarse = spec.coarse_indices()
    got = yield [spec.grid(k) for k in coarse]
    verdicts.update(got)
    ok = [verdicts[spec.grid(k)] for k in coarse]
    first = next((i for i, v in enumerate(ok) if v), None)
    if first is None:
        return SearchResult(speed_kmh=None, censored=False, first_fail_kmh=None, verdicts=verdicts)
    fail = next((i for i in range(first + 1, len(ok)) if not ok[i]), None)
    if fail is None:
        return SearchResult(speed_kmh=spec.grid(coarse[-1]), censored=True, first_fail_kmh=None, verdicts=verdicts)
    good, bad = coarse[fail - 1], coarse[fail]
    while bad - good > 1:
        mid = (good + bad) // 2
        got = yield [spec.grid(mid)]
        verdicts.update(got)
        if verdicts[spec.grid(mid)]:
            good = mid
        else:
            bad = mid
    above = [spec.grid(coarse[i]) for i in range(fail + 1, len(ok)) if ok[i]]
    return SearchResult(speed_kmh=spec.grid(good), censored=False, first_fail_kmh=spec.grid(bad),
                        passes_above=above, verdicts=verdicts)


def run_searches(specs: dict, evaluate: Callable[[list[tuple[object, float]]], Iterable[bool]]) -> dict:
    """Step several searches together; `evaluate` gets one round's [(search key, speed)] and returns verdicts."""
    gens = {key: speed_search(spec) for key, spec in specs.items()}
    pending = {key: gen.send(None) for key, gen in gens.items()}
    results: dict = {}
    while pending:
        batch = [(key, v) for key, speeds in pending.items() for v in speeds]
        verdicts = list(evaluate(batch))
        if len(verdicts) != len(batch):
            raise ValueError("run_searches: evaluate returned the wrong number of verdicts")
        answers: dict = {}
        for (key, v), ok in zip(batch, verdicts, strict=True):
            answers.setdefault(key, {})[v] = bool(ok)
        nxt = {}
        for key, got in answers.items():
            try:
                nxt[key] = gens[key].send(got)
            except StopIteration as stop:
                results[key] = stop.value
        pending = nxt
    return results


def max_passing_speed(passes: Callable[[float], bool], spec: SearchSpec) -> SearchResult:
    """Serial convenience wrapper around `speed_search` for a pass/fail function of speed."""
    return run_searches({0: spec}, lambda batch: [passes(v) for _, v in batch])[0]
