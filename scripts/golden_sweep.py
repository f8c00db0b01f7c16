"""The golden sweep: write it, or check that the current code reproduces it byte for byte.

    python -m scripts.golden_sweep --check      # exit 1 and name the files that differ
    python -m scripts.golden_sweep --write      # regenerate tests/golden/sweep/ (on purpose only)

The run is `tests/golden/sweep.toml`, N = 24, seed 7, batch 8, chunk 10, 21-point coarse grid,
trajectories saved. Every final file is compared: samples.csv, summary.json, trajectories.npz,
envelope.png and histograms.png (the figures depend on the matplotlib version too).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import jaxfin

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "tests" / "golden" / "sweep.toml"
GOLDEN = ROOT / "tests" / "golden" / "sweep"
FILES = ("samples.csv", "summary.json", "trajectories.npz", "envelope.png", "histograms.png")
SETTINGS = dict(n_samples=24, seed=7, batch_size=8, chunk_size=10, n_traj=21, save_trajectories=True)


def run(out: Path) -> None:
    """The golden sweep, written to `out`."""
    jaxfin.sweep(str(CONFIG), out=out, force=True, progress=False, title="golden", **SETTINGS)


def differing(out: Path, files=FILES) -> list[str]:
    """The names of the files in `out` whose bytes differ from the golden ones."""
    return [f for f in files if (out / f).read_bytes() != (GOLDEN / f).read_bytes()]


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
