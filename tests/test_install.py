"""Installs anywhere: the packaging metadata ships every package and the scenarios, the
the launcher never imports the benchmarks, missing optional dependencies (daqp, osqp, matplotlib)
are skipped or named in one line, and (slow) a wheel installed into a fresh virtual environment
runs `reflector-dmpc` from another directory, as .ci/run checks."""
from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _pyproject() -> dict:
    with (ROOT / "pyproject.toml").open("rb") as f:
        return tomllib.load(f)


def test_every_package_and_scenario_is_shipped():
    st = _pyproject()["tool"]["setuptools"]
    packages = set(st["packages"])
    tops = [d for d in ROOT.iterdir() if (d / "__init__.py").is_file() and d.name != "tests"
            and not d.name.startswith(".")]       # not a .venv, not build/ (no __init__.py)
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for d in tops for p in d.rglob("__init__.py")}
    assert on_disk <= packages, f"not in pyproject.toml [tool.setuptools] packages: {on_disk - packages}"
    assert "benchmarks" in packages and "launch" in st["py-modules"]
    # scenarios/ becomes the package data plant/scenarios/*.toml
    assert st["package-dir"]["plant.scenarios"] == "scenarios"
    assert st["package-data"]["plant.scenarios"] == ["*.toml"]
    assert {p.stem for p in (ROOT / "scenarios").glob("*.toml")} >= {"paper", "paper12", "paper24"}
    assert _pyproject()["project"]["scripts"]["reflector-dmpc"] == "launch:main"


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_the_launcher_never_imports_the_benchmarks():
    """benchmarks/ (the bench command with its measurement scripts) is above launcher/: it
    imports the launcher, never the reverse."""
    for f in sorted((ROOT / "launcher").rglob("*.py")):
        bad = {n for n in _imports(f) if n == "benchmarks" or n.startswith("benchmarks.")}
        assert not bad, f"{f.name} imports {bad}"
    assert any(n.startswith("benchmarks") for n in _imports(ROOT / "benchmarks" / "bench.py"))


def test_solver_bench_leaves_out_missing_libraries(monkeypatch):
    from benchmarks import bench_solver
    from benchmarks.bench import solver_ratio

    monkeypatch.setattr(bench_solver, "library_available", lambda name: False)
    rows = bench_solver.bench_size(5, 5)
    methods = {r["method"] for r in rows}
    assert {"lemke", "active-set cold", "active-set warm"} <= methods
    assert not methods & {"daqp", "osqp"}
    assert solver_ratio(rows)["ratio"] is None                 # "n/a" in bench.md, no error
    assert "not installed" in bench_solver.format_ratios(bench_solver.ratios(rows))


def test_experiment_without_matplotlib_is_one_line_exit_2(tmp_path):
    """The figures need matplotlib (extra `plot`): without it, one line naming the fix, exit 2."""
    code = ("import sys; sys.modules['matplotlib'] = None; import launch; "
            f"sys.exit(launch.main(['experiment', 'table3', '--out', {str(tmp_path / 'e')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 2, proc.stderr[-2000:]
    errors = [ln for ln in proc.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and "matplotlib" in errors[0] and "reflector-dmpc[plot]" in errors[0]
    assert "Traceback" not in proc.stderr


def _run(cmd, cwd, timeout=600, env=None):
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, f"{cmd}: exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_runs_from_another_directory(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout (the wheel is built from its files)")
    # the source tree as git sees it (tracked + untracked, minus ignored), so the build leaves
    # no build/ or dist/ in the working tree
    src = tmp_path / "src"
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for rel in filter(None, files):
        f = ROOT / rel.decode()
        if f.is_file():
            (src / rel.decode()).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, src / rel.decode())
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)], tmp_path)
    wheel = next(dist.glob("reflector_dmpc-*.whl"))

    venv = tmp_path / "venv"   # the dependencies come from this interpreter's site-packages
    _run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], tmp_path)
    py, exe = venv / "bin" / "python", venv / "bin" / "reflector-dmpc"
    _run([str(py), "-m", "pip", "install", "-q", "--no-index", str(wheel)], tmp_path)

    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # every module from the venv (not from this checkout through its editable install)
    probe = ("import json, benchmarks.bench_scaling, bus_schemas, controllers, coordinator, launch, "
             "benchmarks.bench, plant.scenario as s; "
             "mods = [benchmarks, bus_schemas, controllers, coordinator, launch, launcher, s]; "
             "print(json.dumps({'files': [m.__file__ for m in mods], 'dir': str(s.SCENARIO_DIR), "
             "'scenarios': s.available_scenarios(), 'mesh': s.load_scenario('paper').mesh.divisions}))")
    got = json.loads(_run([str(py), "-c", probe], work, env=env).stdout)
    for f in got["files"] + [got["dir"]]:
        assert Path(f).resolve().is_relative_to(venv.resolve()), f
    assert {"paper", "paper12", "paper24"} <= set(got["scenarios"]) and got["mesh"] == 16

    assert "usage: reflector-dmpc" in _run([str(exe), "--help"], work, env=env).stdout
    assert "bounded LS" in _run([str(exe), "model-info"], work, env=env).stdout
    _run([str(exe), "run", "--transport", "inproc", "--steps", "5", "--no-monitor"], work, env=env)
    summaries = list((work / "runs").glob("*/summary.json"))
    assert len(summaries) == 1 and json.loads(summaries[0].read_text())["steps"] == 5
    _run([str(exe), "experiment", "table3", "--out", str(work / "t3")], work, env=env)
    assert (work / "t3" / "table3.md").is_file() and (work / "t3" / "table3_field_70V.png").is_file()
    for cmd in ("bench", "monitor", "plant", "export-model"):
        _run([str(exe), cmd, "--help"], work, env=env)
