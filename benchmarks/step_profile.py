"""What one iteration of the sweep's compiled loop executes, and what it costs per lane-step.

1. The compiled program of the sweep's per-sample unit on L lanes,
   `jax.jit(jax.vmap(lambda p: evaluate_params(scenario, p, 101, derivatives=False)))` on the
   benchmark ensemble (`_common.py`): its largest `while` body (the lane loop's iteration),
   counted by opcode — fusions, copies, scatters/gathers, custom-calls, and the `while` loops
   nested in it (in it, or in a computation it calls: a `fori_loop`, a `searchsorted`).
2. Microseconds per lane-step (one loop iteration on one lane) at L lanes, T = 10 s:
   - **solver**: `RosenbrockSolver.observe` on a `vmap` of L solves (the lane loop, the
     no-derivatives batch rule) with an observer that does nothing;
   - **both**: the same with the sweep's `MetricsObserver` (101 coarse points);
   - **observer**: the `MetricsObserver` update alone, on L lanes, in a loop of the same
     number of iterations over the steps of one solve (replayed: each lane's accepted
     steps, recorded by a `SaveGrid`-like recorder), so it does the same work it does in
     the sweep; and `both − solver`, the marginal cost.
   The three are timed interleaved, each the fastest of `--repeats` calls (compilation apart).

Usage: python -m benchmarks.step_profile [--lanes 256] [--repeats 5] [--label NAME] [--smoke]
Writes benchmarks/results/step_profile.json (one entry per `--label`, kept across runs).
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import _common as C
from jaxfin._online import metrics_observer, no_derivatives
from jaxfin._solver import AbstractObserver
from jaxfin._sweep.engine import evaluate_params

_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s*(?:\([^{]*\))?.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_OPCODE = re.compile(r"\s([a-z][a-z0-9\-_]*)\(")
_CALLS = re.compile(r"(?:calls|to_apply|body|condition|branch_computations|true_computation|false_computation)=\{?([%\w.\-, ]+)\}?")


def parse_hlo(text: str) -> dict[str, list[tuple[str, str]]]:
    """{computation: [(opcode, instruction line)]} of an HLO module's text."""
    comps: dict[str, list] = {}
    cur = None
    for line in text.splitlines():
        if cur is None:
            m = _COMP.match(line)
            if m and "=" not in line.split("{")[0].split("(")[0]:
                cur = m.group(1)
                comps[cur] = []
            continue
        if line.strip() == "}":
            cur = None
            continue
        m = _INSTR.match(line)
        if m:
            op = _OPCODE.search(" " + m.group(2))
            comps[cur].append((op.group(1) if op else "?", line))
    return comps


def _callees(line: str) -> list[str]:
    out = []
    for grp in _CALLS.findall(line):
        out += [g.strip().lstrip("%") for g in grp.split(",") if g.strip()]
    return out


def while_body_profile(text: str) -> dict:
    """Op counts of the largest `while` body and the loops nested in it."""
    comps = parse_hlo(text)
    bodies = []
    for instrs in comps.values():
        for op, line in instrs:
            if op == "while":
                m = re.search(r"body=%?([\w.\-]+)", line)
                if m and m.group(1) in comps:
                    bodies.append(m.group(1))
    body = max(bodies, key=lambda b: len(comps[b]))
    counts = collections.Counter(op for op, _ in comps[body])
    # What the body's fusions fuse: a fused scatter/gather is still one (per-lane indexed) write/read.
    fused = collections.Counter()
    for op, line in comps[body]:
        if op == "fusion":
            inner = {o for callee in _callees(line) if callee in comps for o, _ in comps[callee]}
            fused.update(o for o in ("scatter", "gather", "dynamic-update-slice", "dynamic-slice", "sort") if o in inner)

    nested, seen, stack = 0, {body}, [body]
    while stack:  # whiles in the body or in the non-fusion computations it calls
        c = stack.pop()
        for op, line in comps[c]:
            if op == "fusion":
                continue
            if op == "while":
                nested += 1
            for callee in _callees(line):
                if callee in comps and callee not in seen:
                    seen.add(callee)
                    stack.append(callee)
    return dict(
        body=body,
        instructions=len(comps[body]),
        fusions=counts["fusion"],
        copies=counts["copy"],
        nested_whiles=nested,
        scatters=counts["scatter"] + fused["scatter"],
        gathers=counts["gather"] + fused["gather"],
        dynamic_update_slices=counts["dynamic-update-slice"] + fused["dynamic-update-slice"],
        custom_calls=counts["custom-call"],
        conditionals=counts["conditional"],
        by_opcode=dict(counts.most_common()),
    )


class _Nothing(AbstractObserver):
    """Observes nothing (the solver alone)."""

    def init(self, cl, t0, y0):
        return jnp.zeros((), dtype=y0.dtype)

    def update(self, cl, state, step, accept):
        return state


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--lanes", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--T", type=float, default=10.0)
    ap.add_argument("--label", default="current")
    ap.add_argument("--smoke", action="store_true", help="T = 0.5 s, 4 lanes, 1 repeat (step_profile_smoke.json)")
    a = ap.parse_args(argv)
    if a.smoke:
        a.T, a.lanes, a.repeats = 0.5, 4, 1
    L = a.lanes
    sc = C.nominal(T=a.T)
    p = {k: jnp.asarray(v) for k, v in C.sample_params(L, seed=0, scenario=sc).items()}

    # 1. The sweep's program.
    t0 = time.perf_counter()
    sweep = jax.jit(jax.vmap(lambda q: evaluate_params(sc, q, 101, derivatives=False)))
    compiled = sweep.lower(p).compile()
    compile_s = time.perf_counter() - t0
    prof = while_body_profile(compiled.as_text())

    # 2. Per lane-step: the solver alone, with the metrics observer, the observer alone.
    opts = sc.options
    rtol, atol = opts.tolerances
    T = float(opts.T)

    def run_with(make_obs):
        def one(q):
            s = no_derivatives(C.with_params(sc, q))
            cl = s.closed_loop()
            st, res, n_acc, n_rej, t_stop, y_stop = s.options.solver.observe(
                cl, cl.init(), 0.0, T, make_obs(s, cl), rtol=rtol, atol=atol, max_steps=opts.max_steps)
            return st, n_acc, n_rej
        return jax.jit(jax.vmap(one))

    solver_fn = run_with(lambda s, cl: _Nothing())
    both_fn = run_with(lambda s, cl: metrics_observer(s, cl, 101))
    prof_solver = while_body_profile(solver_fn.lower(p).compile().as_text())
    prof_both = while_body_profile(both_fn.lower(p).compile().as_text())
    _, n_acc, n_rej = C.block(solver_fn(p))
    C.block(both_fn(p))
    iters = int(np.max(np.asarray(n_acc) + np.asarray(n_rej)))  # the loop runs until its slowest lane ends
    per = lambda t: t / (iters * L) * 1e6
    # The observer alone: the accepted steps of each lane replayed through MetricsObserver.update.
    replay, rec = _observer_replay(sc, p, iters)
    C.block(replay(p, rec))
    # Interleaved (solver, both, observer, solver, ...), the fastest of each: on a shared
    # machine the three see the same load.
    times = {"solver": [], "both": [], "observer": []}
    for _ in range(a.repeats):
        for name, call in (("solver", lambda: solver_fn(p)), ("both", lambda: both_fn(p)),
                           ("observer", lambda: replay(p, rec))):
            t0 = time.perf_counter()
            C.block(call())
            times[name].append(time.perf_counter() - t0)
    t_solver, t_both = min(times["solver"]), min(times["both"])
    obs_us = per(min(times["observer"]))

    row = dict(label=a.label, lanes=L, iterations=iters, mean_accepted=float(np.mean(n_acc)),
               mean_rejected=float(np.mean(n_rej)), compile_s=compile_s,
               us_per_lane_step_solver=per(t_solver), us_per_lane_step_both=per(t_both),
               us_per_lane_step_observer_alone=obs_us, us_per_lane_step_both_minus_solver=per(t_both - t_solver),
               observer_share_of_solver=obs_us / per(t_solver),
               **{k: v for k, v in prof.items() if k != "by_opcode"}, by_opcode=prof["by_opcode"],
               solver_program=prof_solver, observed_program=prof_both)
    cols = ["fusions", "copies", "nested_whiles", "scatters", "gathers", "dynamic_update_slices", "custom_calls",
            "conditionals", "instructions"]
    print(f"largest while body at L = {L} (the sweep's program compiles in {compile_s:.1f} s)")
    C.print_table([dict(program=name, **{c: pr[c] for c in cols}) for name, pr in
                   (("sweep (evaluate_params)", prof), ("solver + MetricsObserver", prof_both),
                    ("solver alone", prof_solver))], ["program"] + cols)
    print(f"\nµs per lane-step (L = {L}, {iters} iterations, {row['mean_accepted']:.1f} accepted + "
          f"{row['mean_rejected']:.1f} rejected per lane)")
    C.print_table([dict(solver=row["us_per_lane_step_solver"], observer_alone=obs_us,
                        both=row["us_per_lane_step_both"], both_minus_solver=row["us_per_lane_step_both_minus_solver"],
                        observer_over_solver=row["observer_share_of_solver"])],
                  ["solver", "observer_alone", "both", "both_minus_solver", "observer_over_solver"])
    path = C.RESULTS / ("step_profile_smoke.json" if a.smoke else "step_profile.json")
    old = json.loads(path.read_text()) if path.exists() else {}
    runs = old.get("runs", {})
    runs[a.label] = row
    path = C.write_json("step_profile", dict(runs=runs, note=old.get("note", "")), smoke=a.smoke)
    print(f"wrote {path}")


def _observer_replay(sc, p, iters):
    """`MetricsObserver.update` alone (a jitted function of (p, recorded steps)): a loop of
    `iters` iterations on the lanes, iteration i handing each lane its i-th accepted step of
    the same solve (recorded first), so the observer sees the step sequence it sees in the
    sweep. The replay's per-lane reads of the recorded steps are part of its cost."""
    from jaxfin._solver.loop import Step

    opts = sc.options
    rtol, atol = opts.tolerances
    T = float(opts.T)
    n_max = iters

    class Rec(AbstractObserver):
        def init(self, cl, t0, y0):
            n = y0.shape[0]
            z = jnp.zeros((n_max, n), dtype=y0.dtype)
            return (jnp.zeros((), jnp.int32), jnp.zeros((n_max,)), jnp.zeros((n_max,)), z, z, z, z,
                    jnp.zeros((n_max,), bool))

        def buffers(self, st):
            return st[1:]

        def update(self, cl, st, step, accept):
            i = st[0]
            put = lambda b, v: b.at[i].set(jnp.where(accept, v, b[i]))
            return (i + accept.astype(jnp.int32), put(st[1], step.t0), put(st[2], step.t1), put(st[3], step.y0),
                    put(st[4], step.y1), put(st[5], step.k2), put(st[6], step.k3), put(st[7], step.at_break))

    def record(q):
        s = no_derivatives(C.with_params(sc, q))
        cl = s.closed_loop()
        st, *_ = s.options.solver.observe(cl, cl.init(), 0.0, T, Rec(), rtol=rtol, atol=atol,
                                          max_steps=opts.max_steps)
        return st

    rec = C.block(jax.jit(jax.vmap(record))(p))

    def replay(q, rec):
        def one_lane_setup(q):
            s = C.with_params(sc, q)
            cl = s.closed_loop()
            return cl, metrics_observer(s, cl, 101)
        cl, obs = eqx.filter_vmap(one_lane_setup)(q)
        st = eqx.filter_vmap(lambda o, c: o.init(c, jnp.zeros(()), c.init()))(obs, cl)

        def body(i, st):
            def one(o, c, s, r, n):
                j = jnp.minimum(i, n - 1)
                stp = Step(t0=r[1][j], t1=r[2][j], y0=r[3][j], y1=r[4][j], k2=r[5][j], k3=r[6][j], at_break=r[7][j])
                return o.update(c, s, stp, i < n)
            return eqx.filter_vmap(one, in_axes=(eqx.if_array(0),) * 5)(obs, cl, st, rec, rec[0])
        return jax.lax.fori_loop(0, iters, body, st)

    return jax.jit(replay), rec


if __name__ == "__main__":
    main()
