"""The status of one sample: one enumeration, its int8 codes and its words.

The codes are what `evaluate_params` returns (int8) and what the chunks, `samples.csv`
(as words) and `summary.json` (as words) hold; they never change. The precedence of the
codes, top to bottom, is in the package docs (`jaxfin._sweep`). `Status` is an `IntEnum`
(compare a code array with `Status.OK` or with the plain int aliases below); `STATUS` is the
tuple of the words, indexed by code.
"""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """The status of one sample (a code of the `status` column); `.word` is its name there."""

    OK = 0
    SPR_VIOLATED = 1
    SOLVER_FAILED = 2
    NONFINITE = 3
    UNSTABLE_PLANT = 4
    INVALID_SAMPLE = 5
    DIVERGED = 6  # the closed loop blew up (the solver's "diverged" outcome, `jaxfin._solver.base`)

    @property
    def word(self) -> str:
        """The word of `samples.csv` and `summary.json` ("ok", "spr_violated", …)."""
        return self.name.lower()


# The words, indexed by code: ("ok", "spr_violated", "solver_failed", "nonfinite",
# "unstable_plant", "invalid_sample", "diverged"). "ok" and "diverged" are also the solver's
# outcome words (`jaxfin._solver.OUTCOMES`); its other failures are "solver_failed" here.
STATUS = tuple(s.word for s in Status)
# Plain int aliases of the codes (for jnp.where and numpy comparisons).
OK, SPR_VIOLATED, SOLVER_FAILED, NONFINITE, UNSTABLE, INVALID, DIVERGED = (int(s) for s in Status)
