"""Every figure jaxfin draws, one module per kind of result.

Each builds a `matplotlib.figure.Figure` directly (never `pyplot`, never `matplotlib.use`:
a notebook's backend is left alone) under the house `STYLE`, and `jaxfin._io.write_figure`
writes it. `case`: one run (the paper's Fig 2/3); `sweep`: envelope and histograms;
`tune`: the tuning history; `compare`: laws side by side; `studies`: sensitivity and
worst-case bars. `run` is the one drawing of a run's command, θ, u, u_cmd and ±u_max that
`case` and `compare` share; `labels` prints numbers with their units (the registry's for
parameters, `jaxfin._metrics.METRIC_UNITS` for metrics).
"""

from .style import STYLE as STYLE
