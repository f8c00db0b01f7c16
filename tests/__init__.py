"""The test suite, a package so that the reference model (`tests.reference`) and the shared
cases (`tests.reliability_cases`) import by name from the tests, scripts and benchmarks."""
