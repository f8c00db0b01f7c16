"""The golden sweep (tests/golden/): the current code writes the same bytes as the kept run.

This is the check that a refactor changed no behaviour: the sample table, the summary (with
its config hash, which covers the scenario's TOML form, the [uncertain] table and the
settings) and the trajectories must be byte-identical. The figures are compared by
`python -m scripts.golden_sweep --check`, not here: their bytes also depend on the
matplotlib and FreeType versions installed.
"""

from __future__ import annotations

import pytest

from scripts import golden_sweep


@pytest.mark.parametrize("name", ["samples.csv", "summary.json", "trajectories.npz"])
def test_golden_sweep_is_byte_identical(name, golden_run):
    assert (golden_run / name).read_bytes() == (golden_sweep.GOLDEN / name).read_bytes(), (
        f"{name} differs from tests/golden/sweep/{name}: behaviour changed; if on purpose, rerun "
        "`python -m scripts.golden_sweep --write` and say why in the commit"
    )


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("golden")
    golden_sweep.run(out)
    return out
