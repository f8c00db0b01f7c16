"""Which design a co-design returns: the best iterate that is feasible on the validation set,
the initial design included, so that a run that starts feasible never ends infeasible.

The iterates are ranked on the training set — first those feasible with the back-off, by
objective, then the others by their worst normalized violation — and checked on the
validation set in that order, at most `N_CHECKED` of them, then the initial design; the
first that holds every constraint on every validation sample is returned. Validation only
filters (it never ranks: the objective that chooses is the training set's). When none of
those holds, the best-ranked iterate is returned, and the run reports that it is not
feasible.

A candidate is `(violation, signed objective, step, z)`: the worst normalized training
violation with the back-off (≤ 0: feasible), the training objective signed so that lower is
better, the step whose design it is (0: the initial design) and the design in box
coordinates.
"""

from __future__ import annotations

from typing import Any, Callable

N_CHECKED = 3  # iterates checked on the validation set before the initial design


def ranked(candidates: list[tuple]) -> list[tuple]:
    """Training-feasible candidates by objective, then the others by (violation, objective)."""
    feasible = sorted((c for c in candidates if c[0] <= 0.0), key=lambda c: c[1])
    rest = sorted((c for c in candidates if c[0] > 0.0), key=lambda c: (c[0], c[1]))
    return feasible + rest


def _what(c: tuple, n_steps: int) -> str:
    return "the initial design" if c[2] == 0 else ("the last update's design" if c[2] == n_steps else f"step {c[2]}'s design")


def select(candidates: list[tuple], initial: tuple | None, feasible_on_validation: Callable[[tuple], bool], *,
           n_steps: int, n_checked: int = N_CHECKED) -> tuple[tuple, str]:
    """(the candidate to return, why: one sentence for the report). `initial`: the initial
    design's candidate, checked after the first `n_checked` of the ranking (None: it had a
    failed training sample and is no candidate); `feasible_on_validation(c)`: whether
    candidate c holds every constraint on every validation sample; `n_steps`: the steps
    taken (the candidate of step `n_steps` is the last update's design)."""
    order = ranked(candidates)
    if not order:
        raise ValueError("every iterate had a failed training sample: no design to report (see the history)")
    checked = list(order[:n_checked])
    if initial is not None and not any(c[2] == initial[2] for c in checked):
        checked.append(initial)
    failed = []
    for c in checked:
        if feasible_on_validation(c):
            if not failed:
                return c, f"{_what(c, n_steps)}: {_rank(c)}, feasible on the validation set"
            above = ", ".join(_what(f, n_steps) for f in failed)
            return c, (f"{_what(c, n_steps)}, feasible on the validation set: the iterate{'s' * (len(failed) > 1)} ranked "
                       f"above it on the training set ({above}) violate{'s' * (len(failed) == 1)} the validation set")
        failed.append(c)
    names = ", ".join(_what(f, n_steps) for f in failed)
    return order[0], (f"{_what(order[0], n_steps)}: {_rank(order[0])}; none of the designs checked ({names}) is "
                      "feasible on the validation set")


def _rank(c: tuple) -> str:
    """What the best-ranked candidate is on the training set."""
    if c[0] <= 0.0:
        return "the best training-feasible iterate (with the back-off)"
    return "the least violating iterate on the training set (none is feasible there with the back-off)"


def describe(c: tuple, n_steps: int) -> dict[str, Any]:
    """The returned candidate in `codesign.json`: its step and what it is."""
    return {"step": int(c[2]), "what": _what(c, n_steps)}
