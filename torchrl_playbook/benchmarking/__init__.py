"""Benchmark harnesses the scripts in ``benchmarks/`` run: the paper's tables on our data, cell by cell, resumable."""
