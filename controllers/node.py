"""The agent role on the bus: estimate, then answer every iteration with a proposal
(docs/design.md sections 5–7, 9).

`AgentNode` is transport-agnostic (see plant/node.py). Per step k: on measurement k it updates
its state estimate (driven by the voltages the plant applied, measured by the DIC values of the
observation points its model holds) and sets its MPC's state; on accepted trajectories
(k, p, not done) with itself live it solves its LCP and publishes proposal p + 1. Accepted
messages that arrive before their measurement wait for it (the two come from different
publishers and may cross on the bus).

An agent that (re)joins after step 0 takes the others' state estimate (docs/design.md
section 7): when an agent's token appears mid-run the others publish their filter's state
(`Estimate`) after each of the next ``HANDOVER_STEPS`` steps, and the newcomer continues from
the state that ``HANDOVER_QUORUM`` of them sent alike (`estimates_agree`: to rounding, since
two healthy agents' filters can differ in the last bits once one of them computed a slice the
other received); with the same model and the same measurements its filter, and so its cost, is
then the others' and the subspace rule takes its proposals (a cost of its own would make every
iteration a Jacobi step). Until then it answers no iteration: the coordinator probes a joining
agent without waiting for it and counts it live from the step after its first answer
(coordinator/node.py), so its first proposals already share the others' cost.

Where every agent runs the same filter and cost on the same data (``layout`` given: interaction
``all``, the cooperative cost) an agent computes only its rows of the prior and of its MPC's
linear term when a step ends and publishes them (`Slice`, controllers/state_slices.py); at the
next measurement it assembles the whole from the others' slices that pass its check and
computes those that are missing, late or refused itself.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bus_schemas import keys
from bus_schemas.messages import (Accepted, Estimate, Limits, Measurement, Proposal,
                                  RejectCounter, Slice, Slices, StaleFilter)
from bus_schemas.transport import LivelinessEvent, Message
from controllers.estimator import Estimator, EstimatorError, Prior
from controllers.mpc import LocalController
from controllers.state_slices import PriorRows, SliceLayout, StateSlices


class Observer:
    """Feeds an estimator (controllers/estimator.py: `OffsetFreeKalman` or `TruthEstimator`)
    from measurements: the applied voltages of the inputs its model predicts, the DIC values
    of the observation points it holds, and (truth mode) the plant's state (docs/design.md section 7).

    ``target_shift(k)`` (r_i,) [m], optional: the change of the target at step k from the one
    the MPC was built with (a commanded step of the target). The MPC's cost
    ‖ŷ + d − (y_d + Δ)‖ equals ‖ŷ + (d − Δ) − y_d‖, so the MPC is given d − Δ
    (`cost_disturbance`); the estimator itself never sees Δ.
    """

    def __init__(self, estimator: Estimator, obs_rows: np.ndarray, input_ids: np.ndarray,
                 target_shift=None):
        self.estimator = estimator
        self.obs_rows = np.asarray(obs_rows)
        self.input_ids = np.asarray(input_ids)
        self.target_shift = target_shift

    def cost_disturbance(self, d: np.ndarray, k: int) -> np.ndarray:
        """The output disturbance d (r_i,) as the MPC of step k takes it: d − Δ(k)."""
        return d if self.target_shift is None else d - self.target_shift(k)

    def observe(self, meas: Measurement) -> tuple:
        """(z (2nr,), d (r_i,)): the estimate at step k."""
        if meas.k > 0:
            self.estimator.predict(meas.u[self.input_ids])
        est = self.estimator.update(meas.y[self.obs_rows], meas.x_true)
        return est.z, est.d

    def prepare(self) -> None:
        """Between steps: the input-free part of the next time update (`predict`)."""
        self.estimator.prepare()

    @property
    def innovation_form(self) -> bool:
        """Whether the estimator gives its prior before the measurement (an
        `InnovationEstimator`: the agent then anticipates its MPC's linear term, `AgentNode`)."""
        return self.estimator.innovation_form

    def prior(self, u: np.ndarray | None):
        """The estimator's `Prior` for the applied voltages u (m,) of every actuator (None:
        step 0, no time update)."""
        return self.estimator.prior(None if u is None else u[self.input_ids])

    def innovation(self, prior, meas: Measurement) -> np.ndarray:
        """ν = y − ŷ⁻ of the observation points this model holds."""
        return self.estimator.innovation(prior, meas.y[self.obs_rows])

    def commit(self, prior, nu: np.ndarray) -> None:
        self.estimator.commit(prior, nu)

    def uses_fast_gain(self, nu: np.ndarray) -> bool:
        """Whether the update with ν uses the estimator's second, fast gain
        (`OffsetFreeKalman.with_fast_gain`; False for an estimator without one)."""
        fast = getattr(self.estimator, "uses_fast_gain", None)
        return bool(fast is not None and fast(nu))

    @property
    def gain(self) -> np.ndarray:
        """The filter's gain L (2nr + r_i, r_i) (`innovation_form` estimators)."""
        return self.estimator.gain

    def warm_up(self, n_inputs: int) -> None:
        """Touch the estimator's matrices once (`LocalMPC.warm_up`); its state is unchanged."""
        if self.innovation_form:
            self.prior(np.zeros(n_inputs))
            self.estimator.gain @ np.zeros(self.estimator.n_obs)


#: Steps after an agent's token appeared mid-run during which the others hand it their estimate.
HANDOVER_STEPS = 3
#: Measurements missed in a row after which an agent's filter counts as stale (a stopped
#: process that goes on): it then takes the others' estimate like a restarted agent.
AWAY_STEPS = 5
#: Agreeing estimates a newcomer waits for (fewer only when the run has fewer other agents).
HANDOVER_QUORUM = 2
#: Two handed-over estimates agree when every block of the state (x, ẋ, d, u_prev, h) differs
#: by at most this fraction of the block's largest value: rounding, not a different filter.
HANDOVER_RTOL = 1e-9


def estimates_agree(a: np.ndarray, b: np.ndarray, blocks: tuple,
                    rtol: float = HANDOVER_RTOL) -> bool:
    """Whether two filter states a, b (n,) are the same estimate to rounding: for each block
    (a slice of the state, one physical quantity: displacements [m], velocities [m/s], the
    output disturbance [m], voltages [V], a count of steps) max |a − b| ≤ rtol · max(|a|, |b|)
    over the block (a count agrees only when equal).
    Healthy agents' filters agree to ~1e-16 of that (rounding: a slice one agent computed and
    another received); a filter of other data differs by many orders more."""
    if a.shape != b.shape:
        return False
    for blk in blocks:
        x, y = a[blk], b[blk]
        if x.size and np.max(np.abs(x - y)) > rtol * max(np.max(np.abs(x)), np.max(np.abs(y))):
            return False
    return True


class AgentNode:
    """Agent i's process logic: ``start()`` once, then ``handle`` every inbox item."""

    def __init__(self, transport, agent_id: int, mpc: LocalController, observer: Observer,
                 limits: Limits, *, namespace: str = keys.DEFAULT_NAMESPACE,
                 lie_from: int | None = None, layout: SliceLayout | None = None,
                 steps: int | None = None):
        self.bus = transport
        self.id = int(agent_id)
        self.mpc = mpc
        self.observer = observer
        self.limits = limits
        self.ns = namespace
        self.rejects = RejectCounter(f"agent {agent_id}")
        self.fresh = StaleFilter()
        self.k = -1                  # step of the last measurement used
        self._pending: Accepted | None = None
        self._todo: Accepted | None = None   # the iteration to answer (`_flush`)
        self._final = (-2, None)     # (k, U) of the last finished step's accepted trajectory
        # the measurement update in innovation form (docs/design.md section 7): the prior and
        # the MPC's linear term at it are computed when a step ends, for the expected command;
        # after the measurement only products with the innovation ν remain on the path
        self._innovation = observer.innovation_form
        if self._innovation:
            mpc.use_innovation_form(observer.gain)
        self._ahead = None           # (prior, anticipated linear term) for the next measurement
        self._uncommitted = None     # (prior, ν) of the last measurement, committed later
        self.proposals_sent = 0
        self.failed_solves = 0
        self.lie_from = lie_from     # the --lie drill: crafted proposals from this step on
        self._token = None
        self._key_meas = keys.measurement(namespace)
        self._key_acc = keys.accepted(namespace)
        self._key_prop = keys.proposal(namespace, self.id)
        self._key_est = keys.estimate(namespace, self.id)
        # the estimate's handover to an agent that (re)joined (module docstring)
        self._hands_over = self._innovation           # an InnovationEstimator: snapshot / load
        self._agents_seen: set = set()   # other agents with a token
        self._hand_steps = 0             # estimates still to publish (one a step)
        self._needs_estimate = False     # joined after step 0 or went on after a stop
        self._needs_since = -1           # the measurement that made it need one
        self._offers: dict = {}          # {sender: (k, xi)}: the newest estimate of each
        self._last_meas = None           # its last measurement (re-run with a taken estimate)
        self._expected_u = None          # the command its `_ahead` was anticipated for
        self.estimates_taken = 0
        # its rows of the shared prior (module docstring; None: it computes the whole prior)
        self.slices = (StateSlices(PriorRows(observer.estimator, mpc), layout, self.id)
                       if layout is not None and self._innovation else None)
        self._key_slice = keys.prior_slice(namespace, self.id)
        self._key_relay = keys.prior_slices_relayed(namespace)
        self._relay_k = -1               # the last step whose relay arrived
        self._deferred = None            # a measurement waiting for its step's relay
        self.steps = steps               # the run's last measurement (None: not known)
        self._slices_in: dict = {}       # {(k, sender): t} received for a step ahead
        self.slices_computed = 0         # other agents' slices it computed (missing, refused)
        self.slices_refused = 0          # received slices that failed its check

    def start(self) -> None:
        """Ready before the token: the proposal key declared and one throwaway proposal
        computed (the first step of a run costs no declaration, page faults or first calls),
        and, in innovation form, the MPC's linear term at step 0's prior."""
        self.bus.advertise(self._key_prop)
        if self._hands_over:
            self.bus.advertise(self._key_est)
        if self.slices is not None:
            self.bus.advertise(self._key_slice)
        self.mpc.warm_up()
        self.observer.warm_up(self.mpc.n_inputs)
        if self._innovation:           # step 0's prior (no time update) is known already
            self._ahead = self._anticipate(None, 0)
        self.bus.subscribe(self._key_meas)
        self.bus.subscribe(self._key_acc)
        if self._hands_over:
            self.bus.subscribe(keys.estimates(self.ns))
        if self.slices is not None:            # the others' slices, relayed by the coordinator
            self.bus.subscribe(keys.prior_slices_relayed(self.ns))
        self.bus.watch_liveliness(keys.alive_all(self.ns))
        self._token = self.bus.declare_token(keys.alive(self.ns, keys.ROLE_AGENT, self.id))

    def handle(self, item) -> None:
        self._handle(item)
        self._flush()

    def handle_batch(self, items) -> None:
        """The items a busy host delivered at once, in order, answering only the newest live
        iteration among them: an older one's proposal would be stale before it is sent (the
        coordinator has moved on), and solving it only delays the current one."""
        for item in items:
            self._handle(item)
        self._flush()

    def _handle(self, item) -> None:
        if isinstance(item, LivelinessEvent):
            self._on_liveliness(item)
            return
        if not isinstance(item, Message):
            return
        kind = keys.key_kind(item.key)
        if kind == keys.KIND_ESTIMATE:
            self._on_estimate(item)
        elif kind == keys.KIND_SLICES:
            self._on_slices(item)
        elif item.key == self._key_meas:
            meas = self.rejects.decode(item.payload, self.limits, Measurement, key=item.key)
            if meas is not None and self.fresh.accept("plant", meas.k):
                self._on_measurement(meas)
        elif item.key == self._key_acc:
            acc = self.rejects.decode(item.payload, self.limits, Accepted, key=item.key)
            # (k, p, done) in order: the done message of a step the coordinator ended on its
            # budget repeats the (k, p) of the iteration it had already broadcast
            if acc is not None and self.fresh.accept("coordinator", acc.k, 2 * acc.p + acc.done):
                self._on_accepted(acc)

    def tick(self, now: float) -> None:
        """Agents are purely reactive."""

    # -- the estimate's handover (module docstring) --------------------------------------------
    def _on_liveliness(self, ev: LivelinessEvent) -> None:
        try:
            role, j = keys.parse_alive(ev.key)
        except ValueError:
            return
        if role != keys.ROLE_AGENT or j == self.id:
            return
        if not ev.alive:
            self._agents_seen.discard(j)
        elif j not in self._agents_seen:
            self._agents_seen.add(j)
            if self.k >= 0 and self._hands_over:       # a newcomer in a running loop
                self._hand_steps = HANDOVER_STEPS

    def _publish_estimate(self) -> None:
        """After step k's measurement is committed: the filter's state for a newcomer."""
        if self._hand_steps > 0 and not self._needs_estimate:
            self._hand_steps -= 1
            msg = Estimate(agent_id=self.id, k=self.k, xi=self.observer.estimator.snapshot())
            self.bus.publish(self._key_est, msg.encode())

    def _on_estimate(self, item: Message) -> None:
        """An estimate handed over: kept per sender even before this agent knows it needs one
        (a stopped process sees the others' estimates of the step before its first
        measurement after the stop), taken once a quorum of its step or the one before agrees."""
        if item.key == self._key_est or not self._hands_over:
            return
        est = self.rejects.decode(item.payload, self.limits, Estimate, key=item.key)
        if est is None:
            return
        if keys.estimate(self.ns, est.agent_id) != item.key:
            self.rejects.reject(_HandoverRejection("id-mismatch", "estimate agent_id does not "
                                                   "match its key"), item.key)
            return
        if est.xi.size != self.observer.estimator.snapshot().size:
            self.rejects.reject(_HandoverRejection("shape", f"estimate of {est.xi.size} values, "
                                                   "another model's"), item.key)
            return
        self._offers[est.agent_id] = (est.k, est.xi)
        if self._needs_estimate:
            self._take_estimate()

    def _state_blocks(self) -> tuple:
        """The blocks of the filter's state (`estimates_agree`): x, ẋ, d, u_prev and h, the fast
        gain's steps left (a count: agreeing means equal)."""
        est = self.observer.estimator
        nz, r, n = est.state.size, est.disturbance.size, est.snapshot().size
        return (slice(0, nz // 2), slice(nz // 2, nz), slice(nz, nz + r), slice(nz + r, n - 1),
                slice(n - 1, n))

    def _take_estimate(self) -> None:
        """Continue from the estimate of step k that ``HANDOVER_QUORUM`` others sent alike
        (`estimates_agree`), if k is its own step (the rest of this step with it) or the one
        before (its last measurement again, from that estimate)."""
        quorum = min(HANDOVER_QUORUM, max(1, (self.limits.n_agents or 2) - 1))
        if self.k < 0:
            return
        blocks = self._state_blocks()
        offers = [(k, xi) for _, (k, xi) in sorted(self._offers.items())
                  if k in (self.k, self.k - 1)]
        for k, xi in offers:
            same = [xi2 for k2, xi2 in offers if k2 == k and estimates_agree(xi, xi2, blocks)]
            if len(same) >= quorum:
                break
        else:
            return
        estimator = self.observer.estimator
        try:
            estimator.load(xi)
        except EstimatorError as e:          # agreed by a quorum and still not a state
            senders = [j for j, (kj, xj) in self._offers.items()
                       if kj == k and estimates_agree(xi, xj, blocks)]
            for j in senders:
                self.rejects.reject(_HandoverRejection("value", str(e)), keys.estimate(self.ns, j))
                del self._offers[j]
            return
        self._uncommitted = None
        # (it has answered nothing since it needed the estimate: `_flush`)
        if k == self.k - 1:                  # its last measurement, from the taken estimate
            self._ahead = None
            self._measure(self._last_meas)
        elif self._final[0] == k:            # step k is over: the prior of the next one
            self._ahead = self._anticipate(self._expected_u, k + 1)
        else:                                # the rest of step k at the taken estimate
            e = estimator.estimate
            self.mpc.set_state(e.z, self.observer.cost_disturbance(e.d, k))
        self._needs_estimate, self._offers = False, {}
        self.estimates_taken += 1

    def _on_measurement(self, meas: Measurement) -> None:
        """Measurement k, used now, or once the coordinator's relay of step k's slices is in
        when this agent shared its own for step k (`_waits_for_relay`)."""
        if self._deferred is not None:          # a newer one: the older is used as it stands
            self._use_deferred()
        if self._waits_for_relay(meas):
            self._deferred = meas
            return
        self._use_measurement(meas)

    def _waits_for_relay(self, meas: Measurement) -> bool:
        """The relay of step k comes before the coordinator's first iteration of step k
        (coordinator/relay.py), and nothing of step k is computed before that iteration: the
        measurement waits for whichever comes first, so the relay is used however the two
        messages raced."""
        ahead = self._ahead
        return isinstance(ahead, _Shared) and ahead.k == meas.k > self._relay_k

    def _use_deferred(self) -> None:
        meas, self._deferred = self._deferred, None
        self._use_measurement(meas)

    def _use_measurement(self, meas: Measurement) -> None:
        if self.steps is not None and meas.k >= self.steps:
            self.k = meas.k                     # the run's end: no step follows it
            return
        if self._hands_over and (self.k < 0 < meas.k or meas.k > self.k + AWAY_STEPS):
            # (re)joined a running loop, or went on after a stop (SIGSTOP, a frozen host):
            # its filter is stale, take the others' (they hand it over once its token is back)
            self._needs_estimate, self._needs_since = True, meas.k
        elif self._needs_estimate and meas.k > self._needs_since + 3 * HANDOVER_STEPS:
            self._needs_estimate = False        # nobody handed one over: its own goes on
        try:
            if self._innovation:
                self._measure(meas)
            else:
                z, d = self.observer.observe(meas)
                self.mpc.set_state(z, self.observer.cost_disturbance(d, meas.k))
        except EstimatorError as e:           # e.g. truth mode without the plant's state
            self.rejects.reject(_EstimatorRejection(str(e)), self._key_meas)
            return
        self.k = meas.k
        if self._needs_estimate:
            self._last_meas = meas
            self._take_estimate()
        if self._pending is not None and self._pending.k == self.k:
            pending, self._pending = self._pending, None
            self._on_accepted(pending)

    def _measure(self, meas: Measurement) -> None:
        """The Kalman update of measurement k and the MPC's linear term at it, from the prior
        anticipated for the input the plant applied (computed now if it applied another)."""
        self._commit()
        u = meas.u if meas.k > 0 else None
        ahead, self._ahead = self._ahead, None
        if isinstance(ahead, _Shared):       # its slice out: the others' now, or its own work
            ok = ahead.k == meas.k and _same_input(ahead.u, u, self.observer.input_ids)
            ahead = self._gathered(ahead) if ok else None
        if self._slices_in:                  # the slices of this step and before are done with
            self._slices_in = {key: t for key, t in self._slices_in.items() if key[0] > meas.k}
        if ahead is None or not _same_input(ahead[0].u, u, self.observer.input_ids):
            ahead = self._anticipate(u, meas.k)
        prior, anticipated = ahead
        nu = self.observer.innovation(prior, meas)
        if self.observer.uses_fast_gain(nu):  # the anticipated terms are the slow gain's:
            self.observer.commit(prior, nu)   # the update now, the linear term at it
            e = self.observer.estimator.estimate
            self.mpc.set_state(e.z, self.observer.cost_disturbance(e.d, meas.k))
            return
        self.mpc.set_innovation(anticipated, nu)
        self._uncommitted = (prior, nu)       # the filter's own update waits (off the path)

    def _anticipate(self, u: np.ndarray | None, k: int) -> tuple:
        """The prior for measurement k and the MPC's linear term at it."""
        prior = self.observer.prior(u)
        return prior, self.mpc.anticipate(prior.z, self.observer.cost_disturbance(prior.d, k))

    def _share(self, u: np.ndarray, k: int) -> "_Shared":
        """When step k − 1 ends: its rows of the prior for measurement k and the expected
        input u, published (`Slice`); the rest comes from the others (`_gathered`)."""
        xi = self.observer.estimator.snapshot()
        rows = self.slices.rows
        z, d = xi[:rows.nz], xi[rows.nz:rows.nz + rows.r]
        u_prev = xi[rows.nz + rows.r:rows.nz + rows.r + rows.m]
        d_c = self.observer.cost_disturbance(d, k)
        x = rows.x(z, d_c, u_prev, u)
        own = self.slices.own(x)
        sent = own if self.lie_from is None or k < self.lie_from else crafted_slice(own)
        self.bus.publish(self._key_slice, Slice(agent_id=self.id, k=k, t=sent).encode())
        return _Shared(u=u, k=k, x=x, own=own, d=d, d_c=d_c)

    def _gathered(self, sh: "_Shared") -> tuple:
        """(prior, anticipated linear term) of step ``sh.k`` from the slices: its own, the
        others' that pass its check, the rest computed here."""
        received = {j: t for (k, j), t in self._slices_in.items() if k == sh.k}
        t, refused, computed = self.slices.gather(sh.x, sh.own, received)
        for j in refused:
            self.rejects.reject(_CheckRejection("slice-check", f"agent {j}'s slice of step "
                                                f"{sh.k} is not its rows at this state"),
                                keys.prior_slice(self.ns, j))
        self.slices_refused += len(refused)
        self.slices_computed += len(computed)
        parts = self.slices.rows.split(t, sh.d_c)
        prior = Prior(u=sh.u, z=parts["z"], d=sh.d.copy(), y=parts["y"] + sh.d)
        return prior, (parts["f"], parts["c"], parts["g"])

    def _on_slices(self, item: Message) -> None:
        """The coordinator's relay of the slices of a step ahead (coordinator/relay.py): kept
        per sender, each checked against this agent's own state when it is used (`_gathered`)."""
        if self.slices is None or item.key != self._key_relay:
            return
        msg = self.rejects.decode(item.payload, self.limits, Slices, key=item.key)
        if msg is None:
            return
        layout = self.slices.layout
        if msg.t.size != layout.n_rows or msg.have.size != len(layout.bounds):
            self.rejects.reject(_CheckRejection("slices-size", f"{msg.t.size} rows for "
                                                f"{msg.have.size} agents, the layout has "
                                                f"{layout.n_rows} for {len(layout.bounds)}"),
                                item.key)
            return
        if not self.k < msg.k <= self.k + 2:     # a step ahead (a later one's is dropped)
            return
        for n, j in enumerate(sorted(layout.bounds)):
            if msg.have[n] and j != self.id:
                lo, hi = layout.bounds[j]
                self._slices_in[(msg.k, j)] = msg.t[lo:hi]
        self._relay_k = max(self._relay_k, msg.k)
        if self._deferred is not None and self._deferred.k == msg.k:
            self._use_deferred()

    def _commit(self) -> None:
        if self._uncommitted is not None:
            self.observer.commit(*self._uncommitted)
            self._uncommitted = None

    def _on_accepted(self, acc: Accepted) -> None:
        if self._deferred is not None and acc.k >= self._deferred.k:
            self._use_deferred()                # the relay did not come first: go without it
        if acc.done:                     # U(t_k): the next step's unshifted alternative
            self._final = (acc.k, acc.U)
            if self._todo is not None and self._todo.k <= acc.k:
                self._todo = None        # that step is over: nothing to answer
            if acc.k == self.k and (self.steps is None or acc.k + 1 < self.steps):
                # the step is over, another follows: prepare the next time update
                if self._innovation:     # for the command the coordinator sends now,
                    self._commit()       # clip(U_{:,0}) (`Combiner.command`)
                    self._publish_estimate()
                    s = self.mpc.settings
                    self._expected_u = np.clip(acc.U[:, 0], s.u_min, s.u_max)
                    self._ahead = (self._share(self._expected_u, acc.k + 1)
                                   if self.slices is not None
                                   else self._anticipate(self._expected_u, acc.k + 1))
                else:
                    self.observer.prepare()
            return
        if acc.k > self.k:
            self._pending = acc          # its measurement has not arrived yet
            return
        if acc.k < self.k or not acc.live[self.id - 1]:
            return
        self._todo = acc

    def _flush(self) -> None:
        """Answer the iteration of ``_todo`` (if it is still this step's) with a proposal; not
        while its filter waits for the others' estimate (kept: answered once it is taken)."""
        if self._needs_estimate:
            return
        acc, self._todo = self._todo, None
        if acc is None or acc.k != self.k:
            return
        alt = self._final[1] if acc.p == 0 and self._final[0] == acc.k - 1 else None
        refused = getattr(self.mpc, "products_refused", 0)
        prop = self.mpc.solve(acc.U, alt, acc.GU)
        if getattr(self.mpc, "products_refused", 0) > refused:
            self.rejects.reject(_CheckRejection("product-check", f"the G U of step {acc.k}, "
                                                f"iteration {acc.p} is not G times U"),
                                self._key_acc)
        if prop.status != "SOLVED":
            self.failed_solves += 1
        msg = Proposal(agent_id=self.id, k=acc.k, p=acc.p + 1, U=prop.U, cost=prop.cost,
                       status=prop.status, solver_iterations=prop.iterations,
                       solve_time_s=prop.solve_time_s, grad=prop.grad, gd=prop.gd,
                       cost_accepted=prop.cost_accepted, gshift=prop.gshift,
                       ext=prop.ext, gext=prop.gext)
        if self.lie_from is not None and acc.k >= self.lie_from:
            s = self.mpc.settings
            msg = crafted_proposal(msg, acc.U, self.mpc.own_ids, s.u_min, s.u_max)
        self.bus.publish(self._key_prop, msg.encode())
        self.proposals_sent += 1

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None


def crafted_proposal(honest: Proposal, U: np.ndarray, own_ids: np.ndarray, u_min: float,
                     u_max: float) -> Proposal:
    """The ``--lie`` drill's insider: agent i's key answering the accepted U (m, Nu) with its
    own actuators and an extended-block direction ``ext`` over every actuator at the bound
    farthest from U, ``gext`` = 0 (a move that looks free), and a finite huge own gradient
    pointing there (1e300: the combination's products overflow); ``cost_accepted`` is the
    honest one, so the subspace rule takes the proposal (docs/runtime.md, threat model)."""
    far = np.where(U >= 0.5 * (u_min + u_max), u_min, u_max)
    own = far[own_ids]
    grad = -1e300 * np.sign(own - U[own_ids])
    return Proposal(agent_id=honest.agent_id, k=honest.k, p=honest.p, U=own, cost=honest.cost,
                    status="SOLVED", solver_iterations=honest.solver_iterations,
                    solve_time_s=honest.solve_time_s, grad=grad,
                    gd=None if honest.gd is None else np.zeros_like(honest.gd),
                    cost_accepted=honest.cost_accepted,
                    gshift=None if honest.gd is None else np.zeros((U.shape[0], U.shape[1])),
                    ext=far - U, gext=None if honest.gd is None else np.zeros_like(U))


def crafted_slice(honest: np.ndarray) -> np.ndarray:
    """The ``--lie`` drill's slice: the honest rows, each moved by 1e-6 of its size (plus
    1e-12): finite and plausible, a bias that would pass any bound on the numbers' range."""
    return honest + 1e-6 * np.abs(honest) + 1e-12


class _Shared(NamedTuple):
    """A step ahead in slices (`AgentNode._share`): the expected input u (m,) [V], the step k,
    the slices' input x, its own slice, the filter's d and the MPC's d_c."""

    u: np.ndarray
    k: int
    x: np.ndarray
    own: np.ndarray
    d: np.ndarray
    d_c: np.ndarray


def _same_input(expected: np.ndarray | None, applied: np.ndarray | None, ids) -> bool:
    """Whether the input a prior was anticipated for is the one the plant applied."""
    if expected is None or applied is None:
        return expected is None and applied is None
    return np.array_equal(expected, applied[ids])


class _HandoverRejection(Exception):
    """An estimate handed over that this agent cannot take (counted like a rejected message)."""

    def __init__(self, kind: str, detail: str):
        super().__init__(detail)
        self.kind, self.detail = kind, detail


class _CheckRejection(_HandoverRejection):
    """A received slice or G U product this agent does not use (counted like a rejected
    message)."""


class _EstimatorRejection(Exception):
    """A measurement the estimator cannot use (counted like a rejected message)."""

    kind = "estimator"

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail
