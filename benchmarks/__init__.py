"""Benchmarks of the model, plant, substructuring, solver, estimator, bus and scaling.

Each module runs as a script (``python benchmarks/bench_solver.py [--quick]``) and has a
small API that ``launch.py bench`` (benchmarks/bench.py) imports; it is a package so that the
installed ``reflector-dmpc bench`` finds it. The benchmarks sit above the launcher: they import
it, the launcher never imports them.
"""
