"""microfit's benchmarks, beside the library: run each from the repository root as a module,
``python -m benchmarks.bench_eval --quick`` (see ``benchmarks/README.md``)."""
