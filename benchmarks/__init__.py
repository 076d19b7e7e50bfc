"""The benchmarks of sb3_epr: run them as modules, ``python -m benchmarks.<name>``, from the repository root."""
