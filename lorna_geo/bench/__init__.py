"""Benchmarks, one module per area, each with ``run(quick: bool = False) -> dict`` that
measures against a reference in the same process and logs/returns its figures.
``lorna-geo bench [AREA]`` and ``tools/bench_AREA.py`` call them."""
