"""Benchmarks in the paper's layout (``stvo-map bench``): protocols, runner, tables and charts."""
