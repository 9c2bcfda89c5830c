"""The seams a newcomer extends in one module each (docs/design.md section 2): a QP solver, an
estimator, a local controller, a combination rule, a process transport. Each test fails when
the code behind a seam starts to use something the seam does not declare, or names one
implementation, so that a second place would have to change for a new one (as the plant's
`PlantModel` test does, tests/test_simulator.py)."""
import ast
import inspect

import numpy as np
import pytest


def _attributes_of(module, owner: str, *, on_self: bool = True) -> set:
    """The attribute names ``module`` reads of ``<anything>.<owner>`` (or of the name
    ``owner``)."""
    used = set()
    for n in ast.walk(ast.parse(inspect.getsource(module))):
        if not isinstance(n, ast.Attribute):
            continue
        v = n.value
        if on_self and isinstance(v, ast.Attribute) and v.attr == owner:     # x.owner.attr
            used.add(n.attr)
        elif not on_self and isinstance(v, ast.Name) and v.id == owner:
            used.add(n.attr)
    return used


def _declared(protocol) -> set:
    names = {n for n in dir(protocol) if not n.startswith("_")}
    for cls in protocol.__mro__:
        names |= set(getattr(cls, "__annotations__", {}))
    return names


def _names(module) -> set:
    return {n.id for n in ast.walk(ast.parse(inspect.getsource(module))) if isinstance(n, ast.Name)}


def test_every_qp_solver_is_a_qpsolver_and_the_mpc_uses_nothing_else():
    import controllers.mpc
    from controllers.boxqp import QPResult
    from controllers.qp import QP_SOLVERS, QPSolver, make_qp_solver

    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    P, q = A @ A.T + np.eye(6), rng.normal(size=6) * 200
    answers = []
    for name in QP_SOLVERS:
        solver = make_qp_solver(name, P, 0.0, 150.0)
        assert isinstance(solver, QPSolver)
        answers.append(solver.solve(q).u)
    for u in answers[1:]:                         # every solver, the same minimiser
        np.testing.assert_allclose(u, answers[0], rtol=0, atol=1e-9)
    used = _attributes_of(controllers.mpc, "qp") | _attributes_of(controllers.mpc, "qp",
                                                                    on_self=False)
    assert used and used <= _declared(QPSolver), used - _declared(QPSolver)
    result = _attributes_of(controllers.mpc, "res", on_self=False)
    assert result and result <= set(QPResult.__dataclass_fields__), result
    assert "BoxQP" not in _names(controllers.mpc), "LocalMPC builds solvers by make_qp_solver"


def test_both_estimators_are_estimators_and_the_observer_uses_nothing_else():
    import controllers.node
    from controllers.estimator import (Estimator, InnovationEstimator, OffsetFreeKalman,
                                       TruthEstimator)

    truth = TruthEstimator(np.arange(2), 4, 1)
    assert isinstance(truth, Estimator) and not truth.innovation_form
    methods = _declared(InnovationEstimator) - {"n_obs", "innovation_form", "gain"}
    assert OffsetFreeKalman.innovation_form and methods and all(
        callable(getattr(OffsetFreeKalman, n, None))
        or isinstance(getattr(OffsetFreeKalman, n, None), property) for n in methods)
    used = _attributes_of(controllers.node, "estimator") | _attributes_of(
        controllers.node, "estimator", on_self=False)
    assert used and used <= _declared(InnovationEstimator), used - _declared(InnovationEstimator)
    source = inspect.getsource(controllers.node)
    assert "hasattr" not in source and "OffsetFreeKalman" not in _names(controllers.node)


def test_the_agent_uses_nothing_of_its_controller_but_the_local_controller():
    import controllers.node
    from controllers.mpc import LocalController, LocalMPC

    used = _attributes_of(controllers.node, "mpc") | _attributes_of(controllers.node, "mpc",
                                                                      on_self=False)
    assert used and used <= _declared(LocalController), used - _declared(LocalController)
    missing = {n for n in _declared(LocalController) - {"settings", "n_inputs", "own_ids"}
               if not callable(getattr(LocalMPC, n, None))}
    assert not missing, missing
    assert "LocalMPC" not in _names(controllers.node)


def test_a_rule_takes_its_run_options_by_its_signature(monkeypatch):
    """`System.make_combiner` names no rule: a new rule (a `Combiner` subclass in
    coordinator/iteration.py and its `COMBINERS` entry) gets the run options its constructor
    takes, and nothing else."""
    import launcher.system
    from coordinator.iteration import COMBINERS, JacobiCombiner
    from launcher.config import RunConfig
    from launcher.system import rule_options

    source = inspect.getsource(launcher.system.System.make_combiner)
    assert not {rule for rule in COMBINERS if f'"{rule}"' in source or f"'{rule}'" in source}
    cfg = RunConfig(tol=3e-4, stop="decrease", omega=0.5, eps=1e-6, pmax=7, policy="hold")
    assert rule_options(COMBINERS["subspace"], cfg) == dict(pmax=7, policy="hold", tol=3e-4,
                                                            stop="decrease")
    assert rule_options(COMBINERS["jacobi"], cfg) == dict(pmax=7, policy="hold", omega=0.5,
                                                          eps=1e-6)

    class Damped(JacobiCombiner):                 # a new rule with a run option of its own
        def __init__(self, *a, ts: float = 1.0, **kw):
            super().__init__(*a, **kw)
            self.ts = ts

    assert rule_options(Damped, cfg) == dict(pmax=7, policy="hold", omega=0.5, eps=1e-6,
                                             ts=cfg.ts)


def _calls_on(module, factory: str) -> set:
    """The attribute names ``module`` reads of the result of calling ``factory()``."""
    return {n.attr for n in ast.walk(ast.parse(inspect.getsource(module)))
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Call)
            and isinstance(n.value.func, ast.Name) and n.value.func.id == factory}


def test_roles_open_the_process_transport_through_one_seam():
    """The roles, the launcher and the monitor turn their command line into the process
    transport's options through `process_options` (launcher/cli_args.py), never by naming
    Zenoh's `BusOptions` parser."""
    import launcher.monitor
    import launcher.roles
    import launcher.run
    from bus_schemas.transport import PROCESS_TRANSPORT
    from launcher.cli_args import PROCESS_OPTIONS

    assert PROCESS_TRANSPORT in PROCESS_OPTIONS
    for module in (launcher.roles, launcher.run, launcher.monitor):
        assert "bus_options_from_args" not in _names(module), module.__name__


def test_a_process_transport_is_one_module_behind_process_transport():
    """A run between OS processes uses its transport through `ProcessTransport` and
    `ProcessOptions` (bus_schemas/transport.py) alone: the roles, the launcher's run, the
    process run and the monitor import no transport's module, name none of its classes or
    errors, type no transport's name, call nothing of it that `ProcessTransport` does not
    declare and read nothing of its options that `ProcessOptions` does not. So a new process
    transport is its module (its `Transport` and `ProcessTransport`) and its registry
    entries, and no second place changes."""
    import launcher.monitor
    import launcher.roles
    import launcher.run
    import launcher.zenoh_run
    from bus_schemas.transport import (PROCESS_TRANSPORTS, TRANSPORTS, ProcessOptions,
                                       ProcessTransport, process_transport)
    from launcher.cli_args import PROCESS_OPTIONS

    assert set(PROCESS_TRANSPORTS) <= set(TRANSPORTS)
    assert set(PROCESS_TRANSPORTS) == set(PROCESS_OPTIONS)
    for kind in PROCESS_TRANSPORTS:
        seam = process_transport(kind)
        assert isinstance(seam, ProcessTransport), kind
        options = seam.default_options()
        assert isinstance(options, ProcessOptions), kind
        missing = {n for n in _declared(ProcessTransport) if not callable(getattr(seam, n, None))}
        assert not missing, (kind, missing)
    modules = (launcher.roles, launcher.run, launcher.zenoh_run, launcher.monitor)
    # (what each module calls its process transport, and its options)
    seams = {launcher.monitor: "process_bus"}
    option_names = {launcher.roles: "bus_opts", launcher.run: "bus", launcher.zenoh_run: "bus",
                    launcher.monitor: "options"}
    for module in modules:
        name, source = module.__name__, inspect.getsource(module)
        imported = {node.module if isinstance(node, ast.ImportFrom) else alias.name
                    for node in ast.walk(ast.parse(source))
                    if isinstance(node, (ast.Import, ast.ImportFrom))
                    for alias in node.names}
        assert not {m for m in imported if m.startswith(("zenoh", "bus_schemas.zenoh"))}, name
        named = _names(module) | {n.attr for n in ast.walk(ast.parse(source))
                                  if isinstance(n, ast.Attribute)}
        assert not {"BusOptions", "BusConfigError", "ZenohTransport", "ZenohProcess",
                    "InProcTransport"} & named, name
        assert not [k for k in PROCESS_TRANSPORTS if f'"{k}"' in source or f"'{k}'" in source], \
            name
        called = _calls_on(module, "process_transport")
        if module in seams:
            called |= _attributes_of(module, seams[module], on_self=False)
        assert called <= _declared(ProcessTransport), (name, called - _declared(ProcessTransport))
        read = _attributes_of(module, option_names[module], on_self=False)
        assert read <= _declared(ProcessOptions), (name, read - _declared(ProcessOptions))
    assert _calls_on(launcher.roles, "process_transport") and \
        _attributes_of(launcher.monitor, "process_bus", on_self=False)
