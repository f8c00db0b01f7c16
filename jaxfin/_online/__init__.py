"""Metrics computed inside the time loop, from each accepted step's dense output.

`simulate_metrics(scenario)` is the path of sweeps and tuning: it returns the `Metrics` of
`compute_metrics` (same definitions, see `_metrics.py`) and θ(t), u(t) on a coarse grid,
without ever storing the trajectory, so its cost and memory do not depend on the step count.

Per accepted step [t₀, t₁] (`MetricsObserver.update`), with s ∈ [0, 1] the step's fraction:
- θ(s) = c₀·η(s) is RODAS4's cubic dense output (exact within the method's interpolant);
- the controller signals (u, ỹ, u_cmd, θ_cmd(t), θ_ref) are evaluated at the 5 Gauss–Lobatto
  nodes s = 0, (1 ∓ √(3/7))/2, 1/2, 1 (the s = 0 values are the previous step's s = 1);
- integrals (ISE, IAE, ∫u², time saturated) use the 5-point Lobatto rule (exact for
  polynomials of degree 7, so ∫(θ − θ_cmd)² is exact for a constant command);
- peaks (|u|, overshoot, |η_i|) are maxima over the nodes;
- the settling time is the last exit from the band |θ − θ_cmd,f| ≤ 0.02|θ_cmd,f|, the
  rise-time crossings the first times θ reaches 10 % / 90 % of θ_cmd,f: each is *detected*
  per step (a sign change between node values) and the bracketing step's cubic θ(s) is kept
  (`_Bracket`: t₀, h, the two nodes, θ's four dense-output coefficients); it is *located*
  once, after the loop (`MetricsObserver.metrics`), by bisection of that cubic;
- the peak |u| likewise: per step the node maximum (a running max) and a cheap estimate of
  the step's peak (the vertex of the parabola through the best node and its neighbours, no
  evaluation); the two steps with the largest estimates are kept whole and refined once,
  after the loop (`_peak_between_nodes`: each vertex evaluated exactly on the dense state);
- θ(6 s) is read from the step that contains t = 6 s (NaN when T < 6 s: not reached); the coarse θ, u grid from the steps
  that contain its times (θ exactly, u by the quartic through the 5 node values), the next
  grid index carried per lane (the grid is monotone: no search).

So each step does fixed O(1) work, with no loop inside it. Steps without RODAS4's dense-output
form (`DiffraxSolver`'s `DenseStep`) keep nothing: their crossings and peaks are located in
the step itself.
"""

from .observer import BAND, T_THETA_6S, MetricsObserver, MetricsState
from .result import OnlineResult, online_result
from .simulate import (
    GainPeaks,
    forward_mode,
    metrics_observer,
    no_derivatives,
    simulate_metrics,
    simulate_with_metrics,
)

__all__ = ["BAND", "T_THETA_6S", "GainPeaks", "MetricsObserver", "MetricsState", "OnlineResult", "forward_mode",
           "metrics_observer", "no_derivatives", "online_result", "simulate_metrics", "simulate_with_metrics"]
