"""The coordinator's readiness (coordinator/node.py) on the in-process bus: it declares its
token only when every agent is live, or after the ready timeout, and then names the absent."""
import numpy as np
import pytest

from bus_schemas import keys
from bus_schemas.transport import InProcBus
from coordinator.node import CoordinatorNode
from launcher.config import RunConfig
from launcher.system import build_system


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _coordinator(bus, clock, timeout_s):
    system = build_system(RunConfig())
    node = CoordinatorNode(bus.endpoint("coordinator"), system.make_combiner(), system.limits(),
                           now=clock, ready_timeout_s=timeout_s)
    node.start()
    return node


def _missing(node):
    return [e["agent"] for e in node.events if e["event"] == "agent-missing-at-start"]


def _deliver(bus, ep, node, clock):
    while True:
        item = ep.receive(0)
        if item is None:
            break
        node.handle(item)
    node.tick(clock())


def test_token_waits_for_all_agents_then_times_out_naming_the_absent():
    bus, clock = InProcBus(), FakeClock()
    node = _coordinator(bus, clock, timeout_s=5.0)
    watcher = bus.endpoint("plant")
    watcher.watch_liveliness(keys.alive_all(keys.DEFAULT_NAMESPACE))
    agents = [bus.endpoint(f"agent-{i}") for i in range(1, 6)]
    for i, ep in enumerate(agents, start=1):             # agents 1..5 live, 6 never comes
        ep.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_AGENT, i))
    coord_key = keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_COORDINATOR, 0)

    def coordinator_live():
        seen = []
        while (item := watcher.receive(0)) is not None:
            seen.append(item)
        return any(getattr(e, "key", None) == coord_key and e.alive for e in seen)

    clock.t = 4.9
    _deliver(bus, node.bus, node, clock)
    assert not coordinator_live() and not _missing(node)
    clock.t = 5.1
    _deliver(bus, node.bus, node, clock)
    assert coordinator_live()
    assert _missing(node) == [6]


def test_token_at_once_when_every_agent_is_live():
    bus, clock = InProcBus(), FakeClock()
    node = _coordinator(bus, clock, timeout_s=60.0)
    for i in range(1, 7):
        bus.endpoint(f"agent-{i}").declare_token(keys.alive(keys.DEFAULT_NAMESPACE,
                                                            keys.ROLE_AGENT, i))
    _deliver(bus, node.bus, node, clock)
    assert node._token is not None and not _missing(node)


# ------------------------------------------- liveliness is a claim, a proposal is proof
def _loop(system, clock, steps, hung=(), wake_at=None, adaptive=False, deadline=1.0,
          hang_from=0, step_budget=None, wrap=None, rejoin=None):
    """Plant, coordinator and agents on the in-process bus with a fake clock; agents in
    ``hung`` hold a token but never answer (a SIGSTOPped process, or a stale token) until step
    ``wake_at`` (from step ``hang_from``). ``rejoin`` = (i, gone, back, answers): agent i's
    token goes before step ``gone``, a new process of it declares its token before step
    ``back`` and answers nothing before step ``answers`` (busy with its links and its
    backlog). Time advances only when nothing is left to deliver (a wait for a deadline)."""
    from controllers.node import AgentNode
    from plant.node import PlantNode

    bus = InProcBus()
    limits = system.limits()
    coord_ep = bus.endpoint("coordinator")
    coord = CoordinatorNode(wrap(coord_ep) if wrap else coord_ep, system.make_combiner(), limits,
                            now=clock, steps=steps, deadline_s=deadline,
                            adaptive_deadline=adaptive, step_budget_s=step_budget)
    coord.start()
    agents, silent = {}, {}
    for i in system.agent_ids:
        ep = bus.endpoint(f"agent-{i}")
        node = AgentNode(ep, i, system.make_mpc(i), system.make_observer(i), limits)
        node.start()
        (silent if i in hung and hang_from == 0 else agents)[i] = node
    plant = PlantNode(bus.endpoint("plant"), system.make_plant(), limits, steps=steps,
                      agents=system.agent_ids, publish_state=system.cfg.estimator == "truth")
    plant.start()
    waited = []
    for _ in range(200000):
        if rejoin is not None:
            i, gone, back, answers = rejoin
            if plant.plant.k >= gone and i in agents and back > plant.plant.k:
                gone_node = agents.pop(i)
                gone_node.close()
                while gone_node.bus.receive(0) is not None:
                    pass                              # what reached it before it went
                gone_node.bus.close()
            if plant.plant.k >= back and i not in agents and i not in silent:
                node = AgentNode(bus.endpoint(f"agent-{i}-new"), i, system.make_mpc(i),
                                 system.make_observer(i), limits)
                node.start()
                silent[i] = node
            if plant.plant.k >= answers and i in silent:
                agents[i] = silent.pop(i)
        if hang_from and plant.plant.k >= hang_from:
            silent.update({i: agents.pop(i) for i in hung if i in agents})
        if wake_at is not None and plant.plant.k >= wake_at:
            agents.update(silent)
            silent = {}
        progressed = False
        for node in [plant, coord, *agents.values(), *silent.values()]:
            while (item := node.bus.receive(0)) is not None:
                if node in silent.values():
                    continue                          # hung: takes nothing, sends nothing
                node.handle(item)
                progressed = True
            node.tick(clock())
        if plant.finished and not bus.pending():
            break
        if not progressed:
            nxt = coord.next_timeout(clock())
            assert nxt is not None, "stalled"
            waited.append((coord.k, nxt))
            clock.t += nxt + 1e-6
    return coord, plant, waited


def test_a_hung_agent_costs_one_deadline_then_is_only_probed():
    system = build_system(RunConfig(steps=12, estimator="truth", noise=0.0))
    clock = FakeClock()
    coord, plant, waited = _loop(system, clock, 12, hung={2})
    assert plant.finished
    late = [e for e in coord.events if e["event"] == "agent-late"]
    assert [(e["agent"], e["k"]) for e in late] == [(2, 0)]       # one deadline, not 12
    assert len(waited) == 1 and abs(waited[0][1] - 1.0) < 1e-6
    steps = [r for r in coord.records if r["kind"] == "step"]
    assert all(r["live"][1] == 0 for r in steps[1:])            # rows under the policy
    assert 2 in coord.suspended


def test_a_suspended_agent_that_answers_again_is_live_from_the_next_step():
    system = build_system(RunConfig(steps=12, estimator="truth", noise=0.0))
    clock = FakeClock()
    coord, plant, _ = _loop(system, clock, 12, hung={3}, wake_at=5)
    answered = [e for e in coord.events if e["event"] == "agent-answered"]
    assert [e["agent"] for e in answered] == [3] and answered[0]["k"] >= 5
    steps = {r["k"]: r for r in coord.records if r["kind"] == "step"}
    back = answered[0]["k"] + 1
    assert steps[back - 1]["live"][2] == 0 and all(steps[k]["live"][2] == 1
                                                   for k in range(back, 12))
    assert [e["agent"] for e in coord.events if e["event"] == "agent-late"] == [3]


def test_a_token_that_reappears_mid_run_is_probed_and_never_waited_for():
    """Real time: agent 4's token goes before step 3 and a new process of it declares one before
    step 6 but answers nothing before step 9 (busy reconnecting, draining its backlog, waiting
    for the others' estimate). Every step still combines the healthy agents' proposals at once
    (before: the reappearing token was waited for at the next step, which then ended on its
    budget without an iteration, the agent late); from its first answer it is live at the
    next step."""
    system = build_system(RunConfig(steps=14, estimator="truth", noise=0.0))
    coord, plant, waited = _loop(system, FakeClock(), 14, deadline=0.01, step_budget=0.01,
                                 rejoin=(4, 3, 6, 9))
    assert plant.finished and not waited                      # no budget or deadline ran out
    assert not [e for e in coord.events if e["event"] == "agent-late"]
    steps = {r["k"]: r for r in coord.records if r["kind"] == "step"}
    assert all(steps[k]["iterations"] >= 1 for k in range(14))
    answered = [e["k"] for e in coord.events if e["event"] == "agent-answered"]
    assert len(answered) == 1 and answered[0] >= 9
    assert all(steps[k]["live"][3] == 0 for k in range(4, answered[0] + 1))
    assert all(steps[k]["live"] == [1] * 6 for k in range(answered[0] + 1, 14))
    its = {(r["k"], r["p"]): r for r in coord.records if r["kind"] == "iteration"}
    healthy = {"1", "2", "3", "5", "6"}
    assert all(set(its[(k, 1)]["cost"]) == healthy for k in range(4, answered[0] + 1))


def test_a_token_back_before_the_run_started_is_live_at_step_0():
    system = build_system(RunConfig(steps=4, estimator="truth", noise=0.0))
    node = CoordinatorNode(InProcBus().endpoint("coordinator"), system.make_combiner(),
                           system.limits(), deadline_s=1.0)
    from bus_schemas.transport import LivelinessEvent

    key = keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_AGENT, 4)
    node.handle(LivelinessEvent(key, True))
    node.handle(LivelinessEvent(key, False))
    node.handle(LivelinessEvent(key, True))                    # before step 0: at start-up
    assert 4 in node.tokens and 4 not in node.joining and 4 not in node.suspended


def test_the_sim_deadline_follows_the_measured_iteration_time():
    """--clock sim: DEADLINE_FACTOR x the running median of on-time iterations, at least the
    floor, the configured value until DEADLINE_MIN_SAMPLES are in; a late iteration (one that
    ended at a deadline) is not a sample."""
    from coordinator import node as node_mod

    system = build_system(RunConfig(steps=4, estimator="truth", noise=0.0))
    node = CoordinatorNode(InProcBus().endpoint("coordinator"), system.make_combiner(),
                           system.limits(), deadline_s=3.0, adaptive_deadline=True)
    for _ in range(node_mod.DEADLINE_MIN_SAMPLES - 1):
        node._follow_iteration_time(0.2)
    assert node.deadline_s == 3.0                          # not enough samples yet
    node._follow_iteration_time(0.2)
    assert node.deadline_s == pytest.approx(node_mod.DEADLINE_FACTOR * 0.2)   # 4 s: a slow run
    node._late_this_iteration = True
    node._follow_iteration_time(50.0)                      # a deadline wait: not a sample
    assert node.deadline_s == pytest.approx(node_mod.DEADLINE_FACTOR * 0.2)
    for _ in range(node_mod.DEADLINE_WINDOW):
        node._follow_iteration_time(0.002)                 # a fast run: the floor
    assert node.deadline_s == node_mod.DEADLINE_FLOOR_S
    fixed = CoordinatorNode(InProcBus().endpoint("c2"), system.make_combiner(),
                            system.limits(), deadline_s=3.0)
    for _ in range(50):
        fixed._follow_iteration_time(0.2)
    assert fixed.deadline_s == 3.0                         # --iteration-deadline: fixed


def test_a_hung_agent_late_in_the_run_costs_one_deadline():
    system = build_system(RunConfig(steps=30, estimator="truth", noise=0.0))
    coord, plant, waited = _loop(system, FakeClock(), 30, hung={5}, adaptive=True, deadline=1.0,
                                 hang_from=20)
    assert plant.finished and len(waited) == 1              # one deadline in all
    late = [e["k"] for e in coord.events if e["event"] == "agent-late"]
    # it stops answering during step 20: late there if that step asks it again, else at 21
    assert len(late) == 1 and late[0] in (20, 21)


def test_in_real_time_a_hung_agent_is_late_at_the_step_budget_and_costs_one_budget():
    """Real time: the step budget (0.5 Ts) ends the step before the iteration deadline (0.5 Ts
    after the iteration's broadcast) can, so the budget itself marks the agents the others
    answered without late and combines the others' answers (before: one step without an
    iteration); then it is only probed."""
    system = build_system(RunConfig(steps=12, estimator="truth", noise=0.0))
    coord, plant, waited = _loop(system, FakeClock(), 12, hung={2}, deadline=0.01,
                                 step_budget=0.01)
    assert plant.finished
    late = [(e["agent"], e["k"]) for e in coord.events if e["event"] == "agent-late"]
    assert late == [(2, 0)]
    assert len(waited) == 1                                 # one budget in all, not 12
    steps = [r for r in coord.records if r["kind"] == "step"]
    assert all(r["iterations"] >= 1 for r in steps) and steps[0]["late"] == [2]
    first = [r for r in coord.records if r["kind"] == "iteration" and r["k"] == 0][0]
    assert sorted(first["cost"]) == ["1", "3", "4", "5", "6"]   # the answers in hand
    assert 2 in coord.suspended


class _SlowPublication:
    """The coordinator's endpoint, whose ``n``-th publication of an Accepted returns
    ``seconds`` of the clock late (a Zenoh put that waited, --clock sim: congestion control
    BLOCK while a SIGSTOPped peer's queue is full, until its link closed)."""

    def __init__(self, ep, clock, n, seconds):
        self._ep, self._clock, self._n, self._seconds = ep, clock, n, seconds
        self._key = keys.accepted(keys.DEFAULT_NAMESPACE)
        self.published = 0

    def __getattr__(self, name):
        return getattr(self._ep, name)

    def publish(self, key, payload):
        self._ep.publish(key, payload)
        if key == self._key:
            self.published += 1
            if self.published == self._n:
                self._clock.t += self._seconds


def test_a_publication_that_returns_late_makes_no_agent_late():
    """The iteration deadline runs from when the Accepted went out, not from before its
    publication: a put held 5 s (a hung peer's full queue) is nobody's lateness, and the
    healthy agents, who answer as soon as they have it, stay live."""
    system = build_system(RunConfig(steps=8, estimator="truth", noise=0.0))
    clock = FakeClock()
    slow = []
    coord, plant, _ = _loop(system, clock, 8, deadline=1.0,
                            wrap=lambda ep: slow.append(_SlowPublication(ep, clock, 5, 5.0))
                            or slow[0])
    assert plant.finished and slow[0].published > 5 and clock.t >= 5.0
    assert not [e for e in coord.events if e["event"] == "agent-late"]
    steps = [r for r in coord.records if r["kind"] == "step"]
    assert len(steps) == 8 and all(r["live"] == [1] * 6 for r in steps)


def test_an_iteration_nobody_answered_at_the_budget_marks_nobody_late():
    """The budget cuts an iteration in flight (no proposal of it yet): that is the budget's
    doing, not any agent's, and nobody is suspended."""
    from bus_schemas.transport import LivelinessEvent

    system = build_system(RunConfig(steps=4, estimator="truth", noise=0.0))
    limits = system.limits()
    clock = FakeClock()
    node = CoordinatorNode(InProcBus().endpoint("coordinator"), system.make_combiner(), limits,
                           now=clock, deadline_s=0.01, step_budget_s=0.01)
    node.start()
    for i in system.agent_ids:
        node.handle(LivelinessEvent(keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_AGENT, i), True))
    from bus_schemas.messages import Measurement
    from bus_schemas.transport import Message

    m = Measurement(0, 0.0, np.zeros(limits.n_obs), np.zeros(limits.n_inputs), None)
    node.handle(Message(keys.measurement(keys.DEFAULT_NAMESPACE), m.encode()))
    clock.t = 0.02
    node.tick(clock())
    assert not node.in_step and not node.suspended
    assert not [e for e in node.events if e["event"] == "agent-late"]


def test_the_budget_cutting_a_later_iteration_marks_nobody_late():
    """A step that iterates to its budget: when the budget falls between the answers of its
    second iteration, the agents whose answer was still on its way answered the first one, so
    none of them is late (before: the two whose answers were a fraction of a millisecond
    behind the others' were dropped and suspended as late)."""
    from bus_schemas.messages import Measurement, Proposal
    from bus_schemas.transport import LivelinessEvent, Message

    system = build_system(RunConfig(steps=4, estimator="truth", noise=0.0, combine="jacobi"))
    limits = system.limits()
    clock = FakeClock()
    node = CoordinatorNode(InProcBus().endpoint("coordinator"), system.make_combiner(), limits,
                           now=clock, deadline_s=0.01, step_budget_s=0.01)
    node.start()
    ns = keys.DEFAULT_NAMESPACE
    for i in system.agent_ids:
        node.handle(LivelinessEvent(keys.alive(ns, keys.ROLE_AGENT, i), True))
    m = Measurement(0, 0.0, np.zeros(limits.n_obs), np.zeros(limits.n_inputs), None)
    node.handle(Message(keys.measurement(ns), m.encode()))

    def answer(i, p):
        U = np.full((limits.agent_inputs(i), limits.n_moves), 10.0 * p)
        prop = Proposal(agent_id=i, k=0, p=p, U=U, cost=1.0, status="SOLVED",
                        solver_iterations=1, solve_time_s=1e-4)
        node.handle(Message(keys.proposal(ns, i), prop.encode()))

    for i in system.agent_ids:
        answer(i, 1)
    assert node.in_step and node.combiner.p == 1           # not converged: iteration 2 asked
    for i in system.agent_ids[:4]:
        answer(i, 2)
    clock.t = 0.011                                        # the budget, two answers missing
    node.tick(clock())
    assert not node.in_step and not node.suspended
    assert not [e for e in node.events if e["event"] == "agent-late"]
    step = [r for r in node.records if r["kind"] == "step"][-1]
    assert step["iterations"] == 1 and step["late"] == []


def test_a_flood_of_copies_of_a_proposal_costs_one_decode_per_batch():
    """An insider (agent 2's key) sends 10 000 valid copies of its own proposal: a payload equal
    to the last of its key is not decoded again, and of a batch the role loop takes (BATCH_MAX)
    only the newest per proposal key is; the proposal itself is taken as usual."""
    import dataclasses
    from bus_schemas.messages import Measurement, Proposal
    from bus_schemas.transport import LivelinessEvent, Message
    from launcher.roles import BATCH_MAX

    system = build_system(RunConfig(steps=4, estimator="truth", noise=0.0))
    limits = system.limits()
    node = CoordinatorNode(InProcBus().endpoint("coordinator"), system.make_combiner(), limits,
                           deadline_s=1.0)
    node.start()
    for i in system.agent_ids:
        node.handle(LivelinessEvent(keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_AGENT, i), True))
    m = Measurement(0, 0.0, np.zeros(limits.n_obs), np.zeros(limits.n_inputs), None)
    node.handle(Message(keys.measurement(keys.DEFAULT_NAMESPACE), m.encode()))
    prop = Proposal(agent_id=2, k=0, p=1, U=np.zeros((limits.agent_inputs(2), limits.n_moves)),
                    cost=1.0, status="SOLVED", solver_iterations=1, solve_time_s=1e-4)
    flood = [Message(keys.proposal(keys.DEFAULT_NAMESPACE, 2), prop.encode())] * 10000
    decodes = []
    decode = node.rejects.decode
    node.rejects.decode = lambda *a, **kw: decodes.append(1) or decode(*a, **kw)
    for start in range(0, len(flood), BATCH_MAX):
        node.handle_batch(flood[start:start + BATCH_MAX])
    assert len(decodes) == 1                              # copies of the last: not decoded
    assert node.superseded == len(flood) - len(decodes)
    varied = [Message(keys.proposal(keys.DEFAULT_NAMESPACE, 2), dataclasses.replace(
        prop, solve_time_s=1e-4 * (1 + n)).encode()) for n in range(1000)]
    for start in range(0, len(varied), BATCH_MAX):
        node.handle_batch(varied[start:start + BATCH_MAX])
    assert len(decodes) == 1 + -(-len(varied) // BATCH_MAX)   # one per batch
    assert set(node.received) == {2} and node.in_step     # taken once, the step goes on


def test_an_answer_to_the_probe_that_comes_after_the_next_measurement_still_counts():
    """Real time on a busy host: with every agent suspended a step ends at once, so the probe's
    answer comes during the next step; it proves the agent alive all the same."""
    import numpy as np

    from bus_schemas.messages import Measurement, Proposal
    from bus_schemas.transport import LivelinessEvent, Message

    system = build_system(RunConfig(steps=8, estimator="truth", noise=0.0))
    limits = system.limits()
    node = CoordinatorNode(InProcBus().endpoint("coordinator"), system.make_combiner(), limits,
                           deadline_s=1.0)
    node.start()
    for i in system.agent_ids:
        node.handle(LivelinessEvent(keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_AGENT, i), True))
    node.suspended = set(system.agent_ids)             # every agent missed a deadline

    def measurement(k):
        m = Measurement(k, 0.02 * k, np.zeros(limits.n_obs), np.zeros(limits.n_inputs), None)
        node.handle(Message(keys.measurement(keys.DEFAULT_NAMESPACE), m.encode()))

    measurement(0)
    assert not node.in_step                            # nobody to wait for: done at once
    measurement(1)
    nm = limits.n_moves
    m2 = limits.agent_inputs(2)
    answer = Proposal(agent_id=2, k=0, p=1, U=np.zeros((m2, nm)), cost=1.0, status="SOLVED",
                      solver_iterations=1, solve_time_s=1e-4)
    node.handle(Message(keys.proposal(keys.DEFAULT_NAMESPACE, 2), answer.encode()))
    assert 2 not in node.suspended and node.suspended == set(system.agent_ids) - {2}
    measurement(2)
    assert node.in_step and node.expected == {2}       # asked and waited for again
    stale = Proposal(agent_id=3, k=0, p=1, U=np.zeros((limits.agent_inputs(3), nm)), cost=1.0,
                     status="SOLVED", solver_iterations=1, solve_time_s=1e-4)
    node.handle(Message(keys.proposal(keys.DEFAULT_NAMESPACE, 3), stale.encode()))
    assert 3 in node.suspended                         # two steps old: proves nothing now


def test_a_late_agents_actuators_follow_its_last_plan_for_one_horizon_then_the_policy():
    """A hung agent (token kept, no answers) from step 5: its actuators are not dropped to 0 V
    at once (a late agent on a busy host is not a dead one) but follow the plan of its last
    answered step, shifted, for plan_steps = the horizon in periods; then the failure policy."""
    system = build_system(RunConfig(steps=30, estimator="truth", noise=0.0))
    it = system.make_combiner()
    assert it.plan_steps == round(system.settings.horizon / system.settings.ts) == 16
    coord, plant, _ = _loop(system, FakeClock(), 30, hung={2}, hang_from=5)
    late = [(e["agent"], e["k"]) for e in coord.events if e["event"] == "agent-late"]
    # the first step it leaves unanswered: 5, or 6 when step 5 took one iteration that its
    # proposal answered before the loop silenced it
    assert len(late) == 1 and late[0][0] == 2 and late[0][1] in (5, 6), late
    k0 = late[0][1]
    u = np.array([h["u"] for h in plant.history])        # history[j]["u"] = command j − 1
    rows = system.agent_inputs[2]
    cmd = u[1:, rows]                                     # cmd[k]: the command of step k
    end = k0 + 16                                         # the plan: steps k0 .. k0 + 16 − 1
    assert np.abs(cmd[k0:end]).max(axis=1).min() > 1.0   # every step of it: not 0 V
    assert np.abs(np.diff(cmd[k0 + 1:end], axis=0)).max() > 0.0  # its blocks, one per step
    assert np.all(cmd[end:] == 0.0)                       # then --policy zero
    others = np.setdiff1d(np.arange(u.shape[1]), rows)
    assert np.abs(u[end + 1:, others]).max() > 1.0         # the live agents go on


def _lone_agent(system):
    """Agent 1 of ``system`` alone on an in-process bus, the endpoint that hears its proposals
    (the coordinator's), and the plant."""
    from controllers.node import AgentNode

    bus = InProcBus()
    node = AgentNode(bus.endpoint("agent-1"), 1, system.make_mpc(1), system.make_observer(1),
                     system.limits())
    node.start()
    coord = bus.endpoint("coordinator")
    coord.subscribe(keys.proposals(keys.DEFAULT_NAMESPACE))
    return node, coord, system.make_plant()


def test_an_agent_handed_several_iterations_at_once_answers_only_the_newest():
    """A busy host delivers an agent its measurement and two iterations' accepted trajectories
    together (the coordinator went on without it): it answers only the newest, and after the
    step's done message nothing."""
    from bus_schemas.messages import Accepted, Measurement, Proposal, decode
    from bus_schemas.transport import Message

    system = build_system(RunConfig(steps=2, estimator="truth", noise=0.0))
    limits = system.limits()
    node, coord, plant = _lone_agent(system)
    m = plant.measure()
    meas = Measurement(k=0, t=m.t, y=m.y, u=m.u, x_true=np.concatenate([m.x, m.v]))
    U = np.full((system.model.n_inputs, system.settings.n_moves), 20.0)
    live = np.ones(len(system.agent_ids), dtype=bool)
    key_meas = keys.measurement(keys.DEFAULT_NAMESPACE)
    key_acc = keys.accepted(keys.DEFAULT_NAMESPACE)

    def acc(p, done=False):
        return Message(key_acc, Accepted(k=0, p=p, U=U + p, live=live, done=done).encode())

    node.handle_batch([Message(key_meas, meas.encode()), acc(0), acc(1)])
    sent = [decode(item.payload, limits, Proposal) for item in iter(lambda: coord.receive(0), None)]
    assert [(p.k, p.p) for p in sent] == [(0, 2)]
    node.handle_batch([acc(2), acc(3, done=True)])
    assert coord.receive(0) is None                       # the step is over: nothing to answer
    node.handle(acc(3))                                   # a duplicate of an older (k, p): stale
    assert coord.receive(0) is None


def test_an_agent_anticipating_its_kalman_update_proposes_what_the_direct_update_gives():
    """The agent computes its prior and its MPC's linear term when a step ends, for the command
    it expects (docs/design.md section 7); its proposals equal those of the direct update
    (`Observer.observe`, `LocalMPC.set_state`) to rounding, also in a step where the plant
    applied other voltages than the command (then the prior is recomputed)."""
    from bus_schemas.messages import Accepted, Measurement, Proposal, decode
    from bus_schemas.transport import Message
    from controllers.node import AgentNode, Observer

    class Direct(Observer):
        innovation_form = False

    system = build_system(RunConfig(steps=8))
    limits = system.limits()
    nodes, inbox = [], []
    for kind in (Observer, Direct):
        bus = InProcBus()
        obs = system.make_observer(1)
        node = AgentNode(bus.endpoint("agent-1"), 1, system.make_mpc(1),
                         kind(obs.estimator, obs.obs_rows, obs.input_ids), limits)
        node.start()
        ep = bus.endpoint("coordinator")
        ep.subscribe(keys.proposals(keys.DEFAULT_NAMESPACE))
        nodes.append(node)
        inbox.append(ep)
    assert nodes[0]._innovation and not nodes[1]._innovation
    plant = system.make_plant()
    live = np.ones(len(system.agent_ids), dtype=bool)
    key_meas, key_acc = keys.measurement(keys.DEFAULT_NAMESPACE), keys.accepted(keys.DEFAULT_NAMESPACE)
    rng = np.random.default_rng(3)
    m = plant.measure()
    n_in, nm = system.model.n_inputs, system.settings.n_moves
    for k in range(8):
        meas = Measurement(k=k, t=m.t, y=m.y, u=m.u)
        U0 = rng.uniform(0.0, 150.0, (n_in, nm))
        items = [Message(key_meas, meas.encode()),
                 Message(key_acc, Accepted(k=k, p=0, U=U0, live=live, done=False).encode())]
        got = []
        for node, ep in zip(nodes, inbox):
            node.handle_batch(items)
            got.append(decode(ep.receive(0).payload, limits, Proposal))
        fast, direct = got
        scale = np.abs(direct.cost_accepted)
        assert abs(fast.cost_accepted - direct.cost_accepted) <= 1e-10 * scale
        assert abs(fast.cost - direct.cost) <= 1e-10 * scale
        np.testing.assert_allclose(fast.grad, direct.grad, rtol=0,
                                   atol=1e-9 * np.abs(direct.grad).max())
        np.testing.assert_allclose(fast.U, direct.U, rtol=0, atol=1e-6)     # V of 150
        U = rng.uniform(0.0, 150.0, (n_in, nm))
        done = Message(key_acc, Accepted(k=k, p=1, U=U, live=live, done=True).encode())
        for node in nodes:
            node.handle(done)
        applied = U[:, 0] if k != 4 else 0.5 * U[:, 0]     # step 4: not the command
        m = plant.step(applied)
    assert np.abs(nodes[0].observer.estimator.state - nodes[1].observer.estimator.state).max() \
        <= 1e-10 * np.abs(nodes[1].observer.estimator.state).max()


def test_an_agent_takes_the_done_message_of_a_step_ended_on_its_budget():
    """In real time the coordinator ends a step on its budget with the iteration p it already
    broadcast, so its done message repeats (k, p): the agent must still take it (the step's
    final trajectory, the unshifted alternative of the next step's first proposal: with
    ``--coarse none`` the agent sends its product G δ)."""
    from bus_schemas.messages import Accepted, Measurement, Proposal, decode
    from bus_schemas.transport import Message

    system = build_system(RunConfig(steps=3, coarse="none"))
    limits = system.limits()
    node, coord, plant = _lone_agent(system)
    live = np.ones(len(system.agent_ids), dtype=bool)
    key_meas, key_acc = keys.measurement(keys.DEFAULT_NAMESPACE), keys.accepted(keys.DEFAULT_NAMESPACE)
    shape = (system.model.n_inputs, system.settings.n_moves)
    m = plant.measure()

    def acc(k, p, U, done=False):
        return Message(key_acc, Accepted(k=k, p=p, U=U, live=live, done=done).encode())

    node.handle(Message(key_meas, Measurement(k=0, t=m.t, y=m.y, u=m.u).encode()))
    node.handle(acc(0, 0, np.full(shape, 10.0)))
    node.handle(acc(0, 1, np.full(shape, 20.0)))
    final = np.full(shape, 30.0)
    node.handle(acc(0, 1, final, done=True))              # the budget ended step 0 at p = 1
    assert node._final[0] == 0 and np.array_equal(node._final[1], final)
    while coord.receive(0) is not None:
        pass
    m = plant.step(final[:, 0])
    node.handle(Message(key_meas, Measurement(k=1, t=m.t, y=m.y, u=m.u).encode()))
    node.handle(acc(1, 0, np.full(shape, 40.0)))
    prop = decode(coord.receive(0).payload, limits, Proposal)
    assert prop.k == 1 and prop.p == 1 and prop.gshift is not None   # G δ for δ = final − U^0
    node.handle(acc(0, 1, final, done=True))               # a duplicate is still stale
    assert coord.receive(0) is None



# ---------------------------------------------------------------- the end of a run is no failure
def test_agents_leaving_at_the_end_of_the_run_are_no_failure():
    """The agents stop at measurement K, which may reach them before the coordinator (Zenoh
    keeps order per key only): their tokens' disappearance after the last command, seen
    before measurement K, is the run's end: no agent-dead event, none on the telemetry."""
    from bus_schemas.transport import Message
    from controllers.node import AgentNode
    from plant.node import PlantNode

    steps, ns = 3, keys.DEFAULT_NAMESPACE
    system = build_system(RunConfig(steps=steps, estimator="truth", noise=0.0))
    bus, limits = InProcBus(), system.limits()
    tel = bus.endpoint("monitor")
    tel.subscribe(keys.telemetry(ns))
    coord = CoordinatorNode(bus.endpoint("coordinator"), system.make_combiner(), limits,
                            steps=steps, deadline_s=1.0)
    coord.start()
    agents = {i: AgentNode(bus.endpoint(f"agent-{i}"), i, system.make_mpc(i),
                           system.make_observer(i), limits) for i in system.agent_ids}
    for node in agents.values():
        node.start()
    plant = PlantNode(bus.endpoint("plant"), system.make_plant(), limits, steps=steps,
                      agents=system.agent_ids, publish_state=True)
    plant.start()
    held = None
    while held is None:                   # run until measurement K waits for the coordinator
        for node in [plant, coord, *agents.values()]:
            while held is None and (item := node.bus.receive(0)) is not None:
                if node is coord and plant.finished and isinstance(item, Message) \
                        and item.key == keys.measurement(ns):
                    held = item
                else:
                    node.handle(item)
    assert coord.k == steps - 1 and not coord.in_step and not coord.finished
    agents[6].bus.close()                 # agent 6 saw measurement K first and ended
    while (item := coord.bus.receive(0)) is not None:
        coord.handle(item)
    coord.handle(held)
    assert coord.finished
    assert {e["event"] for e in coord.events} == {"agent-alive"}
    while (item := tel.receive(0)) is not None:
        assert b"agent-dead" not in item.payload


def test_an_agent_killed_before_the_last_step_is_still_a_failed_agent():
    from launcher.config import DrillEvent
    from launcher.run import execute

    summary, records, _ = execute(RunConfig(steps=3, estimator="truth", noise=0.0,
                                            kill=(DrillEvent(6, 2),)))
    assert [(f["id"], f["detected_at_step"]) for f in summary["failed_agents"]] == [(6, 2)]
