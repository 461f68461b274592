"""Benchmarks for ``make bench``: each module exposes ``run() -> list[tuple[str, float | str]]``."""
