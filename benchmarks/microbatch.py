"""The sweep's marginal cost per sample for one (microbatch, lanes) configuration.

    python -m benchmarks.microbatch B N1 N2 [CHUNK [N_LANES]]

`jaxfin.sweep` (the public API `jaxfin sweep` runs) of the benchmark ensemble (`_common.py`,
T = 10 s) with `batch_size = B` and `RosenbrockSolver(n_lanes=N_LANES)`: one 1-sample sweep
(compilation), then N1 and N2 samples twice; the marginal time per sample is the smaller of
the two (t(N2) − t(N1))/(N2 − N1). Prints one JSON line and writes
`results/microbatch_B<B>_L<N_LANES>.json`. Run each configuration in its own process, side
by side with the one it is compared with (the landing's note pinned each to one core with
`taskset -c K` and `XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`, so that a loaded machine
does not make XLA's parallel kernels wait on each other).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402

import jaxfin  # noqa: E402

from benchmarks import _common as C  # noqa: E402


def main(argv):
    B, n1, n2 = (int(a) for a in argv[:3])
    chunk = int(argv[3]) if len(argv) > 3 else None
    sc = C.nominal(T=10.0)
    lanes = int(argv[4]) if len(argv) > 4 else sc.options.solver.n_lanes
    sc = eqx.tree_at(lambda s: s.options.solver, sc, dataclasses.replace(sc.options.solver, n_lanes=lanes))

    def run(n):
        t = time.perf_counter()
        r = jaxfin.sweep(sc, C.UNCERTAIN, n_samples=n, seed=0, batch_size=B, n_traj=101, progress=False,
                         **({"chunk_size": chunk} if chunk else {}))
        return time.perf_counter() - t, r

    compile_s, _ = run(1)
    t1, _ = run(n1)
    t2, r = run(n2)
    t1b, _ = run(n1)
    t2b, _ = run(n2)
    out = dict(batch_size=B, n_lanes=lanes, chunk_size=chunk, n1=n1, n2=n2, compile_s=compile_s,
               marginal_ms_per_sample=min(t2 - t1, t2b - t1b) / (n2 - n1) * 1e3,
               steps_mean=float(np.mean(r.num_steps)), statuses=np.unique(np.asarray(r.status)).tolist(),
               machine=C.machine_info())
    print(json.dumps(out))
    C.write_json(f"microbatch_B{B}_L{lanes}", out, smoke=False)


if __name__ == "__main__":
    main(sys.argv[1:])
