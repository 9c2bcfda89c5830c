"""An authenticated agent's proposal moves only what the design lets it move
(coordinator/admission.py): honest proposals of the agents' own MPCs pass, every crafted one of
docs/runtime.md's threat model is refused with the claim that failed, the combination stays
finite and in the box whatever a proposal holds, and end to end a lying agent is refused at
once and the run ends as with that agent killed."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from bus_schemas.messages import Proposal
from controllers.node import crafted_proposal
from launcher.config import DrillEvent, RunConfig
from launcher.system import build_system

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


@pytest.fixture(scope="module")
def system():
    """Agents that send their G-products (``--coarse none``): every claim is on the wire."""
    return build_system(RunConfig(steps=4, coarse="none", overlap=15))


@pytest.fixture(scope="module")
def mpcs(system):
    out = {}
    rng = np.random.default_rng(3)
    for i in system.agent_ids:
        mpc = system.make_mpc(i)
        mpc.set_state(1e-6 * rng.standard_normal(mpc.F.shape[1]))
        out[i] = mpc
    return out


def _U(system, value=40.0, seed=0):
    rng = np.random.default_rng(seed)
    shape = (system.model.n_inputs, system.settings.n_moves)
    return np.clip(value + 30.0 * rng.standard_normal(shape), 0.0, 150.0)


def _proposal(mpc, i, U, p=1, alt=None, k=0):
    lp = mpc.solve(U, alt)
    return Proposal(agent_id=i, k=k, p=p, U=lp.U, cost=lp.cost, status=lp.status,
                    solver_iterations=lp.iterations, solve_time_s=lp.solve_time_s, grad=lp.grad,
                    gd=lp.gd, cost_accepted=lp.cost_accepted, gshift=lp.gshift, ext=lp.ext,
                    gext=lp.gext)


def _admission(system):
    adm = system.make_admission(seed=7)
    adm.new_step()
    return adm


def test_honest_proposals_of_every_agent_pass_over_several_iterations(system, mpcs):
    adm = _admission(system)
    previous = _U(system, seed=1)
    U = _U(system)
    for p in (1, 2, 3):
        for i, mpc in mpcs.items():
            prop = _proposal(mpc, i, U, p=p, alt=previous if p == 1 else None)
            assert adm.refusal(i, prop, U, previous) is None, (i, p)
        U = np.clip(U + np.random.default_rng(p).normal(0, 5, U.shape), 0, 150)


def _check(system, mpcs, change, i=2):
    _OWN.update({j: system.agent_inputs[j] for j in system.agent_ids})
    adm = _admission(system)
    previous, U = _U(system, seed=1), _U(system)
    honest = _proposal(mpcs[i], i, U, alt=previous)
    assert adm.refusal(i, honest, U, previous) is None
    adm.new_step()
    lie = dataclasses.replace(honest, **change(honest, U))
    return adm.refusal(i, lie, U, previous)


@pytest.mark.parametrize("name, change, check", [
    ("huge finite gradient", lambda h, U: {"grad": np.full_like(h.grad, 1e300)}, "gradient"),
    ("gradient x 1e4", lambda h, U: {"grad": 1e4 * h.grad}, "gradient"),
    ("U out of the box", lambda h, U: {"U": h.U + 151.0}, "box"),
    ("cost below its claim", lambda h, U: {"cost": h.cost - 1e-3 * abs(h.cost_accepted)}, "cost"),
    ("one product 0.1 % off", lambda h, U: {"gd": h.gd * np.where(
        np.arange(h.gd.shape[0])[:, None, None] == 0, 1.001, 1.0)}, "cost gd"),
    ("huge products", lambda h, U: {"gd": np.full_like(h.gd, 1e300)}, "cost gd"),
    ("products 0.1 % off, the cost fitted", lambda h, U: _fitted(h, U, 1.001), "gd"),
    ("gext = 0", lambda h, U: {"gext": np.zeros_like(h.gext)}, "gext"),
    ("gshift off", lambda h, U: {"gshift": 1.01 * h.gshift}, "gshift"),
])
def test_every_crafted_claim_is_refused_by_the_check_it_breaks(system, mpcs, name, change, check):
    why = _check(system, mpcs, change)
    assert why is not None and why.check in check.split(), (name, why)


def _fitted(h, U, factor):
    """Every product scaled, the cost made to agree with the scaled products (a careful liar)."""
    gd = h.gd * factor
    d = (h.U - U[_OWN[h.agent_id]]).ravel()
    nm = h.U.shape[1]
    cols = (_OWN[h.agent_id][:, None] * nm + np.arange(nm)).ravel()
    change = float(h.grad.ravel() @ d) + 0.5 * float(d @ gd.reshape(gd.shape[0], -1).sum(0)[cols])
    return {"gd": gd, "cost": h.cost_accepted + change}


_OWN: dict = {}


def test_an_extended_direction_beyond_the_agents_block_is_refused(system, mpcs):
    """The issue's hijack: ext moves every actuator to the far bound with gext = 0."""
    adm = _admission(system)
    far_rows = ~adm.bounds.ext_rows[2]
    assert far_rows.any()                               # 30 actuators, a block of 20

    def hijack(h, U):
        ext = h.ext.copy()
        ext[far_rows] = np.where(U[far_rows] > 75, 0.0, 150.0) - U[far_rows]
        return {"ext": ext}
    assert _check(system, mpcs, hijack).check == "extended"


def test_the_built_in_insider_is_refused(system, mpcs):
    adm = _admission(system)
    U = _U(system)
    lie = crafted_proposal(_proposal(mpcs[2], 2, U), U, mpcs[2].own_ids, 0.0, 150.0)
    assert adm.refusal(2, lie, U) is not None


def test_a_gradient_that_moves_otherwise_than_G_says_within_a_step_is_refused(system, mpcs):
    """f is the step's: g^p − g^{p−1} = (G ΔU)_i; a sender that shifts its gradient in a later
    iteration (within the bound) is caught by the probe."""
    adm = _admission(system)
    U1 = _U(system)
    first = _proposal(mpcs[3], 3, U1)
    assert adm.refusal(3, first, U1) is None
    U2 = np.clip(U1 + 3.0, 0, 150)
    honest = _proposal(mpcs[3], 3, U2, p=2)
    e = 1e-3 * np.abs(honest.grad).max()
    d = honest.U - U2[system.agent_inputs[3]]
    shifted = dataclasses.replace(honest, grad=honest.grad + e,      # its cost fitted to it
                                  cost=honest.cost + e * float(d.sum()))
    assert adm.refusal(3, shifted, U2).check == "gradient"


def test_the_combination_stays_finite_and_in_the_box_whatever_a_rule_computes():
    """The combiner's last line of defence (coordinator/iteration.py `Combiner.combine`): an
    iterate with a non-finite entry is not taken (U^{p−1} stays), one outside the box is
    clipped, whatever the proposals made the rule compute."""
    from coordinator.iteration import Combiner

    class Broken(Combiner):
        def __init__(self, *a, out=None, **kw):
            super().__init__(*a, **kw)
            self.out = out

        def _combine(self, proposals):
            self.U = self.out.copy()
            return {1: 0.0}, True

    inputs = {1: np.array([0, 1])}
    nan = np.array([[np.nan, 20.0], [30.0, 40.0]])
    it = Broken(inputs, 2, 2, out=nan)
    U0 = it.start_step(0, {1: True})
    U, _, _ = it.combine({})
    assert np.array_equal(U, U0) and not it.converged
    it.out = np.array([[1e300, -5.0], [30.0, 40.0]])
    U, _, _ = it.combine({})
    assert np.array_equal(U, [[150.0, 0.0], [30.0, 40.0]])


def _run(tmp_path, name, transport="inproc", steps="60", **kw):
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / name
    args = [sys.executable, "launch.py", "run", "--transport", transport, "--steps", steps,
            "--quiet", "--no-monitor", "--no-multicast", "--namespace", name, "--out", str(out)]
    for opt, value in kw.items():
        args += [f"--{opt}", value]
    p = subprocess.run(args, cwd=Path(__file__).resolve().parent.parent, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    records = [json.loads(line) for line in (out / "telemetry.jsonl").read_text().splitlines()]
    return summary, records


def test_a_lying_agent_is_refused_at_once_and_the_run_ends_as_with_it_killed(tmp_path):
    """--lie 2@20 (in process): refused within 5 steps (here in its first lying iteration),
    failed for the rest of the run (its rows at the failure policy), the final RMS within 5 %
    of --kill 2@20."""
    lie, lie_records = _run(tmp_path, "lie", steps="40", lie="2@20")
    kill, _ = _run(tmp_path, "kill", steps="40", kill="2@20")
    refused = [e for e in lie_records if e.get("event") == "agent-refused"]
    assert [e["agent"] for e in refused] == [2] and 20 <= refused[0]["k"] < 25
    assert lie["absent_agent_steps"] == {"2": 20}
    assert lie["refused_agents"] == [{"id": 2, "step": refused[0]["k"],
                                      "why": refused[0]["why"]}]
    assert abs(lie["rms_final_m"] / kill["rms_final_m"] - 1.0) < 0.05


@pytest.mark.slow
def test_a_lying_agent_over_zenoh_is_refused_and_no_role_crashes(tmp_path):
    """--lie 2@20 with real processes: refused within 5 steps, the run completes (exit 0), every
    role stops because the run ended."""
    s, records = _run(tmp_path, "zlie", transport="zenoh", steps="40", lie="2@20")
    refused = [e for e in records if e.get("event") == "agent-refused"]
    assert [e["agent"] for e in refused] == [2] and 20 <= refused[0]["k"] < 25
    for role in ("plant", "coordinator", *(f"agent-{i}" for i in range(1, 7))):
        why = json.loads((tmp_path / "zlie" / "roles" / f"{role}.json").read_text())["why"]
        assert why == "done", (role, why)


def test_proposals_without_products_are_checked_against_the_shared_hessian():
    """The coarse level on (the default), --overlap 15: the agents send U_i*, their gradient
    and their extended block's direction, no products; the coordinator checks the cost claim
    with its own G, the gradient's bound and the block, and refuses what breaks them."""
    import dataclasses

    system = build_system(RunConfig(steps=4, overlap=15))
    assert not system.settings.products
    rng = np.random.default_rng(3)
    mpc = system.make_mpc(2)
    mpc.set_state(1e-6 * rng.standard_normal(mpc.F.shape[1]))
    adm = _admission(system)
    U = _U(system)
    honest = _proposal(mpc, 2, U)
    assert honest.gd is None and honest.gext is None and honest.ext is not None
    assert adm.refusal(2, honest, U) is None
    far = np.where(U >= 75.0, 0.0, 150.0) - U                 # every actuator to its far bound
    for bad, check in ((dataclasses.replace(honest, ext=far), "extended"),
                       (dataclasses.replace(honest, grad=1e150 * np.ones_like(honest.grad)),
                        "gradient"),
                       (dataclasses.replace(honest, cost=honest.cost - 1e-3 * abs(honest.cost)),
                        "cost")):
        refusal = _admission(system).refusal(2, bad, U)
        assert refusal is not None and refusal.check == check, (check, refusal)
