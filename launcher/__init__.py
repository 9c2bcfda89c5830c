"""Orchestration behind launch.py: runs, drills, experiments, benchmarks."""
