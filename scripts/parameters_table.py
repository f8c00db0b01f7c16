"""docs/parameters.md from the parameter registry (`jaxfin/_params.py`).

    python -m scripts.parameters_table            # rewrite docs/parameters.md
    python -m scripts.parameters_table --check    # exit 1 if it is out of date (the suite runs this)
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from jaxfin._params import PARAMS

DOC = Path(__file__).resolve().parents[1] / "docs" / "parameters.md"


def _value(v) -> str:
    if v is None:
        return "(derived)"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]" if v else "(none)"
    return f"{v:g}" if isinstance(v, float) else str(v)


def render() -> str:
    lines = [
        "# Scenario parameters",
        "",
        "Generated from the registry `jaxfin/_params.py` by `python -m scripts.parameters_table`;",
        "do not edit by hand. *Field* is the path in a `jaxfin.Scenario` (what the Python API's",
        "errors name); *TOML* is `[table] key` in a scenario file (what a file's errors name).",
        "Defaults are in the field's unit (the `_deg` keys are degrees in the file, radians in",
        "the field). *Uncertain*: usable in a sweep's `[uncertain]` table (the number is its",
        "fixed random-stream index); *tunable*: adapted by `jaxfin tune`; *designable*: may be",
        "named in a `[design]` table of `jaxfin codesign`; *calibratable*: may be estimated from",
        "measurements in a `[calibrate.parameters]` table of `jaxfin calibrate` (docs/calibration.md).",
        "",
        "| TOML | field | unit | default | valid | roles | meaning |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in PARAMS:
        table, key = p.toml.split(".")
        if p.choices:
            valid = " / ".join(f'"{c}"' for c in p.choices)
        elif p.kind == "pairs":
            valid = "[[t, v], ...], t non-decreasing"
        elif p.kind == "int":
            valid = f"integer in [{p.low}, {p.high if p.high is not None else 'inf'}]"
        elif p.low is None and p.high is None:
            valid = "finite"
        else:
            valid = p.range_text() + (" (inf allowed)" if p.allow_inf else "")
        roles = ", ".join(r for r, on in ((f"uncertain #{p.uncertain}", p.uncertain is not None), ("tunable", p.tunable), ("designable", p.designable), ("calibratable", p.calibratable)) if on)
        lines.append(f"| `[{table}] {key}` | `{p.path}` | {p.unit or '—'} | {_value(p.default)} | {valid} | {roles} | {p.doc} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if docs/parameters.md is out of date")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        ok = DOC.exists() and DOC.read_text() == text
        print("docs/parameters.md: " + ("up to date" if ok else "OUT OF DATE: run python -m scripts.parameters_table"))
        return 0 if ok else 1
    DOC.write_text(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
