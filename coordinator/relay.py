"""The coordinator's relay of the agents' slices of the shared prior (docs/design.md section 7,
"One filter, S slices").

Each agent publishes its rows of the prior for step k once, when step k − 1 ends (a `Slice`
message). Heard by every other agent, that is S (S − 1) receptions a step, and a reception
costs its process 0.1–0.3 ms of CPU (the Zenoh binding, the decode, the dispatch) whatever its
size: at 24 agents 552 receptions, more CPU than the agents' numerics. The coordinator, which
every agent hears anyway, gathers them and its node sends them on as one `Slices` message:
2 S receptions a step, each agent's count independent of S.

Step k's relay goes out when every agent it waits for has sent its slice (the live ones), or
when measurement k arrives first (what it has; the agents compute the rest). The relay checks
what it can without a filter: the sender's key, the step (the next one or the one after) and
the length (the sender's rows). It cannot check the numbers. Every agent checks each relayed
slice against its own state before use (controllers/state_slices.py `StateSlices.accepts`), so
a relay that alters a slice costs the receivers that slice's work, never a wrong estimate.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Relayed(NamedTuple):
    """What one relay carries (the coordinator's node sends it as a `Slices` message): step k,
    ``have`` (S,) in agent order, the rows of the agents without a slice zero in ``t`` (n_t,)."""

    k: int
    have: np.ndarray
    t: np.ndarray


class SliceRelay:
    """The slices of the steps ahead, per step, until they are relayed (module docstring).
    ``layout``: the agents' rows (a `SliceLayout` of controllers/state_slices.py: ``bounds``
    {id: (lo, hi)}, ``n_rows``, ``size(id)``)."""

    def __init__(self, layout, agents):
        self.layout = layout
        self.agents = sorted(int(i) for i in agents)
        self._index = {i: n for n, i in enumerate(self.agents)}
        self._got: dict = {}            # {k: {agent id: t}}
        self.sent_k = -1                # the last step relayed
        self.relayed = 0                # Slices messages sent
        self.partial = 0                # of which some live agent's slice was missing

    def admissible(self, sender: int, agent_id: int, k: int, t: np.ndarray,
                   k_now: int) -> str | None:
        """Why a slice (``agent_id``, step ``k``, rows ``t``) received on ``sender``'s key,
        the coordinator at step ``k_now``, cannot be relayed; None if it can."""
        if agent_id != sender:
            return "slice agent_id does not match its key"
        if sender not in self._index:
            return f"agent {sender} is not in this run"
        if not (max(k_now, self.sent_k) < k <= k_now + 2):
            return f"step {k} is not one ahead of step {k_now}"
        if t.size != self.layout.size(sender):
            return f"{t.size} rows, agent {sender} has {self.layout.size(sender)}"
        return None

    def take(self, agent_id: int, k: int, t: np.ndarray, expecting) -> Relayed | None:
        """Keep an admissible slice; step k's relay once every agent of ``expecting`` has
        sent (then sent_k = k), else None."""
        got = self._got.setdefault(k, {})
        got[agent_id] = t
        if set(expecting) <= set(got):
            return self._relay(k, complete=True)
        return None

    def at_measurement(self, k: int) -> Relayed | None:
        """Measurement k is out: step k's relay of what arrived if it is not sent yet (None if
        nothing did); every kept slice of step k and before is dropped."""
        out = None
        if k > self.sent_k and self._got.get(k):
            out = self._relay(k, complete=False)
        self.sent_k = max(self.sent_k, k)
        self._got = {j: g for j, g in self._got.items() if j > k}
        return out

    def _relay(self, k: int, complete: bool) -> Relayed:
        t = np.zeros(self.layout.n_rows)
        have = np.zeros(len(self.agents), dtype=bool)
        for i, t_i in self._got.pop(k).items():
            lo, hi = self.layout.bounds[i]
            t[lo:hi] = t_i
            have[self._index[i]] = True
        self._got = {j: g for j, g in self._got.items() if j > k}
        self.sent_k = k
        self.relayed += 1
        self.partial += not complete
        return Relayed(k, have, t)
