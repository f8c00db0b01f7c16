"""The import contract of pyproject.toml ([tool.importlinter], docs/architecture.md): the layers
(CLI > results > studies > plots | study layer > model core > solver, registry > utilities),
studies that never import one another, and no import cycle between sibling modules."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    # lint-imports puts its working directory first on the path: run it where the tree is.
    return subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command as c; "
                           "sys.exit(c())", "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_the_import_contract_holds():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "3 kept, 0 broken" in r.stdout, r.stdout


def test_a_study_importing_another_breaks_the_contract(tmp_path):
    # The same check on a copy of the tree with one study importing another: it must fail,
    # naming the import (the contract is not vacuous).
    shutil.copytree(ROOT / "jaxfin", tmp_path / "jaxfin", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    with open(tmp_path / "jaxfin" / "_calibrate" / "run.py", "a") as f:
        f.write("\nfrom .._codesign import problem as _problem  # a study standing on another\n")
    r = _lint(tmp_path)
    assert r.returncode != 0
    assert "jaxfin._calibrate.run -> jaxfin._codesign" in r.stdout, r.stdout
    assert "Studies never import one another BROKEN" in r.stdout, r.stdout
