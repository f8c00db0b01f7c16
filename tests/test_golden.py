"""The golden sweep (tests/golden/): the current code writes the same bytes as the kept run.

This is the check that a refactor changed no behaviour: the sample table, the summary (with
its config hash, which covers the scenario's TOML form, the [uncertain] table and the
settings) and the trajectories must be byte-identical. The figures are compared by
`python -m scripts.golden_sweep --check`, not here: their bytes also depend on the
matplotlib and FreeType versions installed.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

import jaxfin

from scripts import golden_sweep


@pytest.mark.parametrize("name", ["samples.csv", "summary.json", "trajectories.npz"])
def test_golden_sweep_is_byte_identical(name, golden_run):
    assert (golden_run / name).read_bytes() == (golden_sweep.GOLDEN / name).read_bytes(), (
        f"{name} differs from tests/golden/sweep/{name}: behaviour changed; if on purpose, rerun "
        "`python -m scripts.golden_sweep --write` and say why in the commit"
    )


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
