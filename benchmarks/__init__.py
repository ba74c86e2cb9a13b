"""``brachyprep bench`` (:mod:`.report`) and the speed-vs-error benchmark scripts (``bench_*.py``,
run as ``python -m brachyprep.benchmarks.bench_kinv`` or ``python benchmarks/bench_kinv.py``),
sharing :mod:`.common`."""
