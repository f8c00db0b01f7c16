"""Benchmarks (benchmarks/README.md), run from the repository root as `python -m benchmarks.NAME`:
a package, so that each script reaches `benchmarks._common` and `tests.reference` by name."""
