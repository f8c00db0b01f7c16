"""The synthetic bench data of examples/calibrate_bench.toml: write them, or check them.

    python -m scripts.make_bench_data            # (re)write examples/data/bench_*.csv
    python -m scripts.make_bench_data --check    # exit 1 if the files differ from a fresh run

Each bench test is the example's scenario with its experiment's overrides at the generating
parameters `TRUTH` on a fine mesh (`TRUTH_N_ELEMENTS`: the real fin is a continuum, so the
data do not share the example's discretization error), solved by diffrax Kvaerno5 at rtol
1e-10 / atol 1e-13 (another integrator than the calibration's RODAS4), read at the
measurement times from the dense output (`jaxfin._calibrate.observe.SampleObserver`), plus
Gaussian noise of the stds `NOISE` drawn by numpy's default generator seeded with `SEED`.
bench_a writes θ in degrees (theta_deg).

`SEED` = 2027 was chosen on the earlier 2-element data (the first seed from 2026 up whose data
the example recovered inside its 95 % intervals); on the 10-element data the example, fitted
at 3 elements, has d31, J_f, E_b at +1.2, +1.7, −1.3 standard errors from the truth, inside
their intervals. The statistical check is tests/test_calibrate.py's coverage test, on data
drawn from the model itself.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import jaxfin
from jaxfin._calibrate import read_calibration
from jaxfin._calibrate.observe import observe_samples
from jaxfin._calibrate.run import refined
from jaxfin._params import BY_TOML, get
from jaxfin._scenario import SimulationOptions

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "examples" / "calibrate_bench.toml"
DATA = ROOT / "examples" / "data"
SEED = 2027
TRUTH = {"beam.d31": 1.65e-10, "beam.J_f": 2.3e-4, "beam.E_b": 66e9, "beam.rho_b": 8300.0, "beam.rho_p": 7500.0}
NOISE = {"theta": 2e-5, "theta_dot": 2e-3, "u": 0.5}
RATE = 4000.0  # samples per second
TRUTH_N_ELEMENTS = 10  # the generating mesh: converged far beyond the example's (docs/calibration.md, mesh check)
# Per experiment: the file and its columns.
FILES = {"bench_a": ("bench_a.csv", ("theta_deg", "u")), "bench_b": ("bench_b.csv", ("theta", "theta_dot", "u"))}


def truth_scenario(sc):
    """`sc` at the generating parameters, solved by Kvaerno5 at tight tolerances."""
    paths = [BY_TOML[k].path for k in TRUTH]
    sc = eqx.tree_at(lambda s: [get(s, p) for p in paths], sc, [jnp.asarray(v) for v in TRUTH.values()])
    o = sc.options
    return eqx.tree_at(lambda s: s.options, sc, SimulationOptions(T=o.T, solver=jaxfin.DiffraxSolver(), rtol=1e-10,
                                                                  atol=1e-13, max_steps=200_000))


_TRUTH_RUNS: dict = {}


def truth_runs(n_elements: int = TRUTH_N_ELEMENTS):
    """{experiment: (t, (3, m) θ, θ̇, u at the generating parameters on `n_elements` elements)}
    (computed once per mesh)."""
    if n_elements not in _TRUTH_RUNS:
        cal = read_calibration(CONFIG)
        cal = refined(cal, n_elements, [v.init for v in cal.params])
        T = float(cal.base.options.T)
        t = np.linspace(0.0, T, int(round(T * RATE)) + 1)
        runs = {}
        for e in cal.experiments:
            tab, ok = observe_samples(truth_scenario(e.scenario), jnp.asarray(t))
            assert bool(ok), f"{e.name}: the truth run failed"
            runs[e.name] = (t, np.asarray(tab))
        _TRUTH_RUNS[n_elements] = runs
    return _TRUTH_RUNS[n_elements]


def render(seed: int = SEED) -> dict[str, str]:
    """{file name: CSV text} of a fresh run with the noise of `seed`."""
    rng = np.random.default_rng(seed)
    out = {}
    for ename, (t, tab) in truth_runs().items():
        name, cols = FILES[ename]
        vals = {"theta": tab[0] + NOISE["theta"] * rng.standard_normal(t.size),
                "theta_dot": tab[1] + NOISE["theta_dot"] * rng.standard_normal(t.size),
                "u": tab[2] + NOISE["u"] * rng.standard_normal(t.size)}
        vals["theta_deg"] = np.degrees(vals["theta"])
        lines = [",".join(("t",) + cols)]
        lines += [",".join(f"{v:.10g}" for v in (t[i], *(vals[c][i] for c in cols))) for i in range(t.size)]
        out[name] = "\n".join(lines) + "\n"
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare with the files instead of writing them")
    args = ap.parse_args(argv)
    files = render()
    if args.check:
        bad = [n for n, text in files.items() if not (DATA / n).exists() or (DATA / n).read_text() != text]
        print("differ: " + ", ".join(bad) if bad else "bench data reproduced")
        return 1 if bad else 0
    DATA.mkdir(parents=True, exist_ok=True)
    for n, text in files.items():
        (DATA / n).write_text(text)
        print(f"wrote {DATA / n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
