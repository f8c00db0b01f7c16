"""The golden sweep: write it, or check that the current code reproduces it.

    python -m scripts.golden_sweep --check      # exit 1 and name the files whose bytes differ
    python -m scripts.golden_sweep --write      # regenerate tests/golden/sweep/ (on purpose only)

Two levels. `differing` (what --check runs) is byte identity: the same code on the same
machine writes the same bytes. `mismatches` (what tests/test_golden.py runs) holds every
structural part exactly (columns, keys, statuses, booleans, shapes, dtypes, the config hash)
and every float to `RTOL` relative (with an absolute floor of `RTOL` times the column's or the
array's largest magnitude, for values that cancel to near zero such as an SPR margin): XLA's
CPU code generator picks its vector instructions by the processor (AVX2, AVX-512), and the
last bits of a sum or an eigenvalue move with them (seen: 2e-12 relative between two machines
of the same kind). A behaviour change moves them by the solver's tolerance, 1e-6 and up.

The run is `tests/golden/sweep.toml`, N = 24, seed 7, batch 8, chunk 10, 21-point coarse grid,
trajectories saved. Every final file is compared: samples.csv, summary.json, trajectories.npz,
envelope.png and histograms.png (the figures depend on the matplotlib version too).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import tempfile
from pathlib import Path

import jaxfin

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "tests" / "golden" / "sweep.toml"
GOLDEN = ROOT / "tests" / "golden" / "sweep"
FILES = ("samples.csv", "summary.json", "trajectories.npz", "envelope.png", "histograms.png")
RTOL = 1e-9
SETTINGS = dict(n_samples=24, seed=7, batch_size=8, chunk_size=10, n_traj=21, save_trajectories=True)


def run(out: Path) -> None:
    """The golden sweep, written to `out`."""
    jaxfin.sweep(str(CONFIG), out=out, force=True, progress=False, title="golden", **SETTINGS)


def differing(out: Path, files=FILES) -> list[str]:
    """The names of the files in `out` whose bytes differ from the golden ones."""
    return [f for f in files if (out / f).read_bytes() != (GOLDEN / f).read_bytes()]


def _close(a: float, b: float, scale: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= RTOL * max(abs(a), abs(b), scale)


def _number(x: str):
    try:
        return float(x)
    except ValueError:
        return None


def _csv_mismatches(got: bytes, want: bytes) -> list[str]:
    g = list(csv.reader(io.StringIO(got.decode())))
    w = list(csv.reader(io.StringIO(want.decode())))
    if g[0] != w[0] or len(g) != len(w):
        return [f"header or row count: {g[0]} x {len(g)} vs {w[0]} x {len(w)}"]
    out = []
    for j, col in enumerate(w[0]):
        nums = [_number(r[j]) for r in w[1:]]
        scale = max((abs(x) for x in nums if x is not None and not math.isnan(x)), default=0.0)
        for i, (rg, rw) in enumerate(zip(g[1:], w[1:])):
            a, b = _number(rg[j]), _number(rw[j])
            if rg[j] == rw[j]:
                continue
            # Only floats may differ, and only in their last bits; integers, booleans, statuses never.
            if a is None or b is None or "." not in rw[j] + rg[j] and "e" not in rw[j] + rg[j] or not _close(a, b, scale):
                out.append(f"row {i} {col}: {rg[j]!r} vs {rw[j]!r}")
    return out


def _json_mismatches(g, w, path="", scale=0.0) -> list[str]:
    if isinstance(w, dict):
        if not isinstance(g, dict) or sorted(g) != sorted(w):
            return [f"{path or '/'}: keys {sorted(g) if isinstance(g, dict) else type(g)} vs {sorted(w)}"]
        # Numbers of one dict (a metric's statistics) share one scale.
        sc = max((abs(v) for v in w.values() if isinstance(v, float) and math.isfinite(v)), default=0.0)
        return [m for k in w for m in _json_mismatches(g[k], w[k], f"{path}/{k}", sc)]
    if isinstance(w, list):
        if not isinstance(g, list) or len(g) != len(w):
            return [f"{path}: {g!r} vs {w!r}"]
        sc = max((abs(v) for v in w if isinstance(v, float) and math.isfinite(v)), default=0.0)
        return [m for i, (a, b) in enumerate(zip(g, w)) for m in _json_mismatches(a, b, f"{path}[{i}]", sc)]
    if isinstance(w, float) and isinstance(g, float):
        return [] if _close(g, w, scale) else [f"{path}: {g!r} vs {w!r}"]
    return [] if g == w and type(g) is type(w) else [f"{path}: {g!r} vs {w!r}"]


def _npz_mismatches(got: Path, want: Path) -> list[str]:
    import numpy as np

    with np.load(got, allow_pickle=False) as g, np.load(want, allow_pickle=False) as w:
        if sorted(g.files) != sorted(w.files):
            return [f"arrays {sorted(g.files)} vs {sorted(w.files)}"]
        out = []
        for k in w.files:
            a, b = g[k], w[k]
            if a.shape != b.shape or a.dtype != b.dtype:
                out.append(f"{k}: {a.shape} {a.dtype} vs {b.shape} {b.dtype}")
            elif a.dtype.kind != "f":
                if not np.array_equal(a, b):
                    out.append(f"{k}: values differ")
            else:
                fin = np.isfinite(b)
                scale = float(np.max(np.abs(b[fin]), initial=0.0))
                same_nan = np.array_equal(np.isnan(a), np.isnan(b))
                ok = np.abs(a - b) <= RTOL * np.maximum(np.maximum(np.abs(a), np.abs(b)), scale)
                if not same_nan or not np.all(ok | ~fin):
                    out.append(f"{k}: largest difference {float(np.nanmax(np.abs(a - b))):.3g}")
        return out


def mismatches(out: Path, name: str) -> list[str]:
    """What in `out/name` differs from the golden file beyond the last bits of its floats
    (see the module docstring); [] when it matches."""
    got, want = out / name, GOLDEN / name
    if got.read_bytes() == want.read_bytes():
        return []
    if name.endswith(".csv"):
        return _csv_mismatches(got.read_bytes(), want.read_bytes())
    if name.endswith(".json"):
        return _json_mismatches(json.loads(got.read_text()), json.loads(want.read_text()))
    if name.endswith(".npz"):
        return _npz_mismatches(got, want)
    return ["bytes differ"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", action="store_true", help="compare a fresh run with tests/golden/sweep/")
    g.add_argument("--write", action="store_true", help="regenerate tests/golden/sweep/")
    args = ap.parse_args(argv)
    if args.write:
        GOLDEN.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as d:
            run(Path(d))
            for f in FILES:
                (GOLDEN / f).write_bytes((Path(d) / f).read_bytes())
        print(f"wrote {', '.join(FILES)} to {GOLDEN}")
        return 0
    with tempfile.TemporaryDirectory() as d:
        run(Path(d))
        bad = differing(Path(d))
    print("golden sweep: " + ("identical" if not bad else "DIFFERS in " + ", ".join(bad)))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
