"""The golden sweep (tests/golden/): the current code writes what the kept run wrote.

This is the check that a refactor changed no behaviour: the sample table, the summary (with
its config hash, which covers the scenario's TOML form, the [uncertain] table and the
settings) and the trajectories must match in every structural part exactly and in every
float to 1e-9 relative (`scripts.golden_sweep.mismatches`: XLA's CPU code differs in the
last bits between processors, AVX2 or AVX-512; a behaviour change moves results by the
solver's tolerance). Byte identity on one machine, and the figures, are checked by
`python -m scripts.golden_sweep --check`, not here: the figures' bytes also depend on the
matplotlib and FreeType versions installed.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

import jaxfin

from scripts import golden_sweep


@pytest.mark.parametrize("name", ["samples.csv", "summary.json", "trajectories.npz"])
def test_golden_sweep_is_reproduced(name, golden_run):
    bad = golden_sweep.mismatches(golden_run, name)
    assert not bad, (
        f"{name} differs from tests/golden/sweep/{name}: behaviour changed; if on purpose, rerun "
        "`python -m scripts.golden_sweep --write` and say why in the commit:\n" + "\n".join(bad[:10])
    )


def test_golden_comparison_catches_a_change_beyond_the_last_bits(golden_run, tmp_path):
    """The tolerant comparison is not blind: a 1e-7 relative change of one metric, a flipped
    status and a changed trajectory point are each caught; 1e-12 is not."""
    rows = (golden_sweep.GOLDEN / "samples.csv").read_text().splitlines()
    head = rows[0].split(",")
    j = head.index("peak_voltage")
    def with_change(fn):
        r = rows[1].split(",")
        r[j] = fn(r[j]) if not isinstance(fn, str) else r[j]
        if isinstance(fn, str):
            r[head.index("status")] = fn
        (tmp_path / "samples.csv").write_text("\n".join([rows[0], ",".join(r), *rows[2:]]) + "\n")
        return golden_sweep.mismatches(tmp_path, "samples.csv")
    assert with_change(lambda x: repr(float(x) * (1 + 1e-12))) == []
    assert with_change(lambda x: repr(float(x) * (1 + 1e-7)))
    assert with_change("diverged")
    z = dict(np.load(golden_sweep.GOLDEN / "trajectories.npz"))
    z["u"] = z["u"].copy()
    z["u"][3, 5] *= 1 + 1e-7
    np.savez(tmp_path / "trajectories.npz", **z)
    assert golden_sweep.mismatches(tmp_path, "trajectories.npz")
    z["u"][3, 5] = np.load(golden_sweep.GOLDEN / "trajectories.npz")["u"][3, 5] * (1 + 1e-13)
    np.savez(tmp_path / "trajectories.npz", **z)
    assert golden_sweep.mismatches(tmp_path, "trajectories.npz") == []


def test_golden_sweep_loads_as_its_table(golden_run):
    """`jaxfin.load(dir).to_pandas()` is samples.csv, read independently by the csv module."""
    df = jaxfin.load(golden_run).to_pandas()
    with (golden_run / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(df.columns) == list(rows[0]) and len(df) == len(rows)
    for col in df.columns:
        want = [x[col] for x in rows]
        got = df[col].tolist()
        if col == "status":
            assert got == want
        else:  # numbers (and True/False/empty): the CSV's repr round-trips exactly; nan == nan here
            col_ = df[col]
            got = col_.astype("Float64").to_numpy(dtype=float, na_value=np.nan) if str(col_.dtype) == "boolean" else np.asarray(got, dtype=float)
            np.testing.assert_array_equal(got, np.asarray([{"True": 1, "False": 0, "": "nan"}.get(v, v) for v in want], dtype=float))


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("golden")
    golden_sweep.run(out)
    return out
