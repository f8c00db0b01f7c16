"""The documentation site builds strictly (`mkdocs build --strict`: a broken link, a missing
anchor, a page outside the nav or an API object mkdocstrings cannot find fails it), offline,
and the README keeps its promises: the two opening commands, the second being `.ci/run`'s test
command, at most ~200 lines, and a link to every page of the site."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def nav_pages() -> list[str]:
    """The pages named in mkdocs.yml's nav (plain text: the file has no YAML tags)."""
    text = (ROOT / "mkdocs.yml").read_text()
    nav = text[text.index("\nnav:") :]
    return re.findall(r":\s*([\w./-]+\.md)\s*$", nav, flags=re.M)


def test_every_docs_page_is_in_the_nav_and_linked_from_the_readme():
    pages = nav_pages()
    on_disk = sorted(p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md"))
    assert sorted(pages) == on_disk
    for page in pages:
        if page != "index.md":  # the site's home holds the README's introduction
            assert f"(docs/{page}" in README, f"README does not link docs/{page}"
    # The API reference names every public object of the package.
    import types

    import jaxfin

    api = set(re.findall(r"^::: jaxfin\.(\w+)$", (ROOT / "docs" / "api.md").read_text(), flags=re.M))
    public = {n for n in dir(jaxfin) if not n.startswith("_") and not isinstance(getattr(jaxfin, n), types.ModuleType)}
    assert api == public, (sorted(public - api), sorted(api - public))


def test_readme_opens_with_the_two_commands_and_stays_short():
    first_block = re.search(r"```bash\n(.*?)```", README, flags=re.S).group(1).splitlines()
    assert first_block[0] == "pip install . && jaxfin reproduce"
    # The second is .ci/run's: its pip line and its pytest line, joined.
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    pip = next(line for line in ci if line.startswith("pip install"))
    pytest_cmd = next(line for line in ci if line.startswith("python -m pytest"))
    assert pip.split(" || ")[0] == 'pip install -q ".[test]"'
    assert first_block[1] == f'pip install ".[test]" && {pytest_cmd}'
    assert len(README.splitlines()) <= 200
    assert "python -m venv" in README


def test_the_site_builds_strictly(tmp_path):
    # Offline: mkdocstrings reads the package from the tree (griffe, no import of remote
    # inventories), and no plugin that fetches anything is configured.
    config = (ROOT / "mkdocs.yml").read_text()
    assert "inventories" not in config and "import:" not in config and "paths: [.]" in config
    # Not skipped when mkdocs is missing: the test extra installs the docs extra, and a suite
    # that silently skips the build proves nothing.
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                        "-d", str(tmp_path / "site")], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "WARNING" not in r.stderr, r.stderr
    site = tmp_path / "site"
    # Every nav page is rendered, and the API page holds the docstrings (not empty stubs).
    for page in nav_pages():
        html = site / (page[:-3] + "/index.html" if page != "index.md" else "index.html")
        assert html.exists(), html
    api = (site / "api" / "index.html").read_text()
    assert 'id="jaxfin.Scenario"' in api and 'id="jaxfin.sweep"' in api
    assert "What tuning bought" in (site / "tune" / "index.html").read_text()
