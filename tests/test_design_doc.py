"""docs/design.md is the design of record: every "docs/design.md section N" cited anywhere in the
repository names a section that exists, nothing cites a design file outside the repository,
every file a text cites exists, and every choice list is its registry's (each check is shown to
catch a synthetic case too)."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CITE = re.compile(r"design\.md[\s,()]*(?:sections?\s+|§\s*)([0-9][0-9.,–\- and]*)")


def _text_files():
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("needs a git checkout")
    for rel in out:
        p = ROOT / rel
        if p.suffix in (".py", ".md", ".toml", ".txt", ".cfg", "") and p.is_file():
            try:
                yield rel, p.read_text()
            except UnicodeDecodeError:
                continue


def test_every_cited_section_exists():
    design = (ROOT / "docs" / "design.md").read_text()
    sections = {int(m) for m in re.findall(r"^## (\d+)\. ", design, re.M)}
    assert sections == set(range(1, 12))
    bad, count = [], 0
    for rel, text in _text_files():
        if rel == "docs/design.md":
            continue
        for m in CITE.finditer(text):
            count += 1
            line = text.count("\n", 0, m.start()) + 1
            for n in map(int, re.findall(r"\d+", m.group(1))):
                if n not in sections:
                    bad.append(f"{rel}:{line}: section {n}")
    assert count > 100 and not bad, bad


def test_nothing_refers_outside_the_repository():
    pattern = re.compile(r"DESIGN\.md|\.\./shared|paper/[\w.-]+\.(?:txt|pdf)")
    hits = [f"{rel}: {m.group(0)}" for rel, text in _text_files()
            if rel != "tests/test_design_doc.py" for m in pattern.finditer(text)]
    assert not hits, hits


#: File names that stand for any file (examples in the docs).
_PLACEHOLDERS = {"scenarios/x.toml", "NAME.md"}
_CITED_PATH = re.compile(r"(?<![\w/.-])((?:plant|controllers|coordinator|bus_schemas|launcher|"
                         r"numerics|benchmarks|tests|docs|scenarios)/[\w/-]*\.(?:py|md|toml))")
_CITED_DOC = re.compile(r"(?<![\w/.-])([A-Z][A-Z_]*\.md)\b")


def _missing_cited_files(files, docs: set) -> tuple[list, int]:
    """(the citations of ``files`` [(path, text)] that name no file of the repository, the
    number of citations): a path into it that does not exist, a document name not in ``docs``."""
    bad, count = [], 0
    for rel, text in files:
        for pattern, exists in ((_CITED_PATH, lambda q: (ROOT / q).exists()),
                                (_CITED_DOC, lambda q: q in docs)):
            for m in pattern.finditer(text):
                count += 1
                if m.group(1) not in _PLACEHOLDERS and not exists(m.group(1)):
                    bad.append(f"{rel}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(1)}")
    return bad, count


def test_every_cited_file_exists():
    """A path into the repository (``controllers/boxqp.py``) names a file of the repository; a
    document cited by its name (``README.md``) is one of the repository's documents."""
    docs = {p.name for p in ROOT.rglob("*.md") if ".git" not in p.parts}
    bad, count = _missing_cited_files(_text_files(), docs)
    assert count > 100 and not bad, bad


def test_a_cited_file_that_does_not_exist_is_found():
    gone = ["controllers/" + "no_such_solver.py", "docs/" + "gone.md", "CHANGELOG" + ".md"]
    text = f"See controllers/boxqp.py and README.md, not {gone[0]},\n{gone[1]} or {gone[2]}."
    bad, count = _missing_cited_files([("x.py", text)], {"README.md"})
    assert count == 5 and bad == [f"x.py:1: {gone[0]}", f"x.py:2: {gone[1]}", f"x.py:2: {gone[2]}"]


def _registries() -> dict[str, tuple]:
    """Every choice list of the program by the name of its one definition."""
    from bus_schemas.transport import TRANSPORTS
    from controllers.boxqp import BoxQP
    from controllers.mpc import COST_MODES
    from controllers.qp import QP_SOLVERS
    from controllers.prediction import MOVES
    from controllers.reduced_model import EXTERIOR_MODES, INTERACTION_MODES
    from coordinator.iteration import COMBINERS, FAILURE_POLICIES, STOP_RULES
    from launcher.config import CONTROLLERS, ESTIMATORS, ROLES
    from numerics.free_set import COARSE_CORRECTIONS
    from plant.mismatch import INITIAL_STATES
    from plant.newmark import SETTINGS
    from plant.node import CLOCKS, COORDINATOR_LOSS

    named = {"bus_schemas.transport.TRANSPORTS": TRANSPORTS,
             "controllers.boxqp.BoxQP.METHODS": BoxQP.METHODS,
             "controllers.qp.QP_SOLVERS": QP_SOLVERS,
             "controllers.mpc.COST_MODES": COST_MODES, "controllers.prediction.MOVES": MOVES,
             "controllers.reduced_model.EXTERIOR_MODES": EXTERIOR_MODES,
             "controllers.reduced_model.INTERACTION_MODES": INTERACTION_MODES,
             "coordinator.iteration.COMBINERS": COMBINERS,
             "coordinator.iteration.FAILURE_POLICIES": FAILURE_POLICIES,
             "coordinator.iteration.STOP_RULES": STOP_RULES,
             "launcher.config.CONTROLLERS": CONTROLLERS,
             "launcher.config.ESTIMATORS": ESTIMATORS, "launcher.config.ROLES": ROLES,
             "numerics.free_set.COARSE_CORRECTIONS": COARSE_CORRECTIONS,
             "plant.mismatch.INITIAL_STATES": INITIAL_STATES, "plant.newmark.SETTINGS": SETTINGS, "plant.node.CLOCKS": CLOCKS,
             "plant.node.COORDINATOR_LOSS": COORDINATOR_LOSS}
    return {name: tuple(value) for name, value in named.items()}


def _retyped_choice_lists(files, registries: dict) -> list:
    """Where a Python file of ``files`` [(path, text)] types a registry's names again as a
    literal tuple, list or set (the registry's own definition in its module aside)."""
    import ast

    by_names: dict[frozenset, list] = {}                 # (QP_SOLVERS holds BoxQP's methods)
    for name, names in registries.items():
        by_names.setdefault(frozenset(names), []).append(name)
    bad = []
    for rel, text in files:
        if not rel.endswith(".py") or rel.startswith("tests/"):
            continue
        module = rel.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
        tree = ast.parse(text)
        defining = {id(node.value) for node in ast.walk(tree)
                    if isinstance(node, (ast.Assign, ast.AnnAssign))}
        for node in ast.walk(tree):
            if not (isinstance(node, (ast.Tuple, ast.List, ast.Set)) and len(node.elts) >= 2
                    and all(isinstance(e, ast.Constant) and isinstance(e.value, str)
                            for e in node.elts)):
                continue
            names = by_names.get(frozenset(e.value for e in node.elts), ())
            homes = {name.rsplit(".", 1)[0].removesuffix(".BoxQP") for name in names}
            if names and not (module in homes and id(node) in defining):
                bad.append(f"{rel}:{node.lineno}: the names of {names[0]} typed again")
    return bad


def test_every_choice_list_is_read_from_its_registry():
    """A run option's choices are one registry's names, and no source file types a registry's
    names again as a literal tuple, list or set (the registry's own definition aside): a new
    combination rule, QP method, transport, ... is added in its registry alone."""
    from launcher.config import options

    registries = _registries()
    known = {frozenset(names) for names in registries.values()}
    for opt in options():
        if opt.choices:
            assert frozenset(opt.choices) in known, (
                f"--{opt.name}: choices {opt.choices} are no registry's (add it to _registries)")
    bad = _retyped_choice_lists(_text_files(), registries)
    assert not bad, "\n".join(bad)


def test_a_choice_list_typed_outside_its_registry_is_found():
    registries = {"coordinator.iteration.COMBINERS": ("subspace", "jacobi")}
    home = 'COMBINERS = ("subspace", "jacobi")\n'
    elsewhere = 'import argparse\nCHOICES = ["jacobi", "subspace"]\nx = ("jacobi", "other")\n'
    assert _retyped_choice_lists([("coordinator/iteration.py", home)], registries) == []
    assert _retyped_choice_lists([("launcher/config.py", home + elsewhere)], registries) == [
        "launcher/config.py:1: the names of coordinator.iteration.COMBINERS typed again",
        "launcher/config.py:3: the names of coordinator.iteration.COMBINERS typed again"]
