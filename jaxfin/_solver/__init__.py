"""Time integration of the closed loop: one seam, several solvers (see base.py)."""

from .base import OUTCOMES as OUTCOMES, AbstractSolver as AbstractSolver, RawSolution as RawSolution, outcome_word as outcome_word
from .diffrax_solver import DiffraxSolver as DiffraxSolver
from .loop import AbstractObserver as AbstractObserver, SaveGrid as SaveGrid, Step as Step
from .rosenbrock import RosenbrockSolver as RosenbrockSolver, StructuredRodas4 as StructuredRodas4
