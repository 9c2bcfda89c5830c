"""Bus messages and their validating codec (bus_schemas/messages.py, docs/design.md section 9):
round trips, hostile payloads (each rejected with DecodeError of the right kind, never
anything else), rejection counting and the stale/duplicate filter."""
from __future__ import annotations

import logging
import math
import tracemalloc

import msgpack
import numpy as np
import pytest

from bus_schemas.messages import (
    DEFAULT_MAX_BYTES,
    SCHEMA_VERSION,
    KINDS,
    MAX_STEP,
    Accepted,
    Command,
    DecodeError,
    Limits,
    LimitsError,
    Measurement,
    MessageError,
    Proposal,
    RejectCounter,
    Slice,
    Slices,
    StaleFilter,
    Telemetry,
    decode,
)

# r = 12 observation points, S = 3 agents owning 2 + 3 + 1 = 6 inputs, Nu = 2, 7 states.
LIMITS = Limits.for_partition(12, (2, 3, 1), 2, n_state=7)


def sample_messages(seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    return [
        Measurement(5, 0.1, rng.normal(0, 1e-4, 12), rng.uniform(0, 150, 6),
                    rng.normal(size=7)),
        Measurement(0, 0.0, rng.normal(0, 1e-4, 12), np.zeros(6), None),
        Proposal(2, 5, 3, rng.uniform(0, 150, (3, 2)), -12.5, "solved", 17, 2.5e-4),
        Accepted(5, 0, rng.uniform(0, 150, (6, 2)), np.array([True, False, True]), False),
        Accepted(5, 15, rng.uniform(0, 150, (6, 2)), np.ones(3, bool), True),
        Command(5, rng.uniform(0, 150, 6), 15, False),
        Command(6, np.full(6, 70.0), 0, True),
        Telemetry("iteration", 5, {"p": 3, "rho": [1e-3, 2e-9, 0.0], "cost": -1.25,
                                   "converged": False, "note": "ok",
                                   "agents": {"1": 2.5e-4, "live": [1, 0, 1], "who": "x"}}),
        Telemetry("event", 9, {}),
        Slice(3, 6, rng.normal(size=5)),
        Slices(6, np.array([True, False, True]), rng.normal(size=9)),
        Accepted(5, 2, rng.uniform(0, 150, (6, 2)), np.ones(3, bool), False,
                 rng.normal(size=(6, 2))),
        Proposal(2, 5, 3, rng.uniform(0, 150, (3, 2)), -12.5, "solved", 17, 2.5e-4,
                 rng.normal(size=(3, 2)), rng.normal(size=(3, 6, 2)), -11.0,
                 rng.normal(size=(6, 2)), rng.normal(size=(6, 2)), rng.normal(size=(6, 2))),
    ]


def wire(msg) -> dict:
    """The decoded msgpack map of a message (to be tampered with)."""
    return msgpack.unpackb(msg.encode(), raw=False)


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def reject_kind(payload: bytes, limits: Limits = LIMITS, expected=None) -> str:
    with pytest.raises(DecodeError) as info:
        decode(payload, limits, expected)
    assert info.value.kind in KINDS
    return info.value.kind


MEAS, PROP, ACC, CMD, TEL = (sample_messages()[i] for i in (0, 2, 3, 5, 7))


# ----------------------------------------------------------------------------- round trip

@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(msg):
    out = decode(msg.encode(), LIMITS)
    assert type(out) is type(msg)
    assert out == msg
    for name in ("y", "u", "x_true", "U", "live"):
        a, b = getattr(msg, name, None), getattr(out, name, None)
        if isinstance(a, np.ndarray):
            assert b.dtype == a.dtype and b.shape == a.shape
            assert b.tobytes() == a.tobytes()  # bit-exact
            assert not b.flags.writeable
    assert decode(msg.encode(), LIMITS, expected=type(msg)) == msg


def test_round_trip_keeps_special_floats_bit_exact():
    y = np.array([-0.0, 5e-324, 1.7976931348623157e308, -2.2250738585072014e-308,
                  np.nextafter(1.0, 2.0), 1e-5, -1e-5, 0.1, 3.0, -7.5, 1e100, 0.0])
    out = decode(Measurement(1, 0.02, y, np.zeros(6)).encode(), LIMITS)
    assert out.y.tobytes() == y.tobytes()
    assert math.copysign(1.0, out.y[0]) == -1.0


def test_wire_format_is_the_documented_one():
    m = wire(PROP)
    assert m["schema"] == "proposal" and m["v"] == SCHEMA_VERSION == 9
    assert m["grad"] is None and m["gd"] is None     # a proposal without subspace data
    assert m["U"]["dtype"] == "<f8" and m["U"]["shape"] == [3, 2]
    assert m["U"]["data"] == np.ascontiguousarray(PROP.U, "<f8").tobytes()
    live = wire(ACC)["live"]
    assert live == {"dtype": "|b1", "shape": [3], "data": b"\x01\x00\x01"}
    assert wire(MEAS)["x_true"]["shape"] == [7]
    assert wire(sample_messages()[1])["x_true"] is None
    full = wire(sample_messages()[-1])
    assert full["grad"]["shape"] == [3, 2] and full["gd"]["shape"] == [3, 6, 2]
    assert full["gshift"]["shape"] == [6, 2] and wire(PROP)["gshift"] is None
    assert full["ext"]["shape"] == full["gext"]["shape"] == [6, 2] and wire(PROP)["ext"] is None
    assert full["cost_accepted"] == -11.0


# The encodings of schema version 2, stored when the codec was hand-written per message
# (before the fields drove it), moved to version 3 by hand (the version byte, and the
# proposal's map header for its two more keys ext and gext, nil here) and to version 4 (the
# version byte: ext goes as its non-zero rows), to version 5 (the version byte: the Slice
# message is new), to version 6 (the version byte, and the accepted message's map header for
# its key GU, nil here) and to version 7 (the version byte, and the proposal's key "pivots"
# renamed "solver_iterations"): the wire format must not change by a byte.
REFERENCE_ENCODINGS = [
    (Measurement(3, 0.06, np.array([1e-5, -2e-5]), np.array([70.0]), None),
     "87a6736368656d61ab6d6561737572656d656e74a17609a16b03a174cb3faeb851eb851eb8a17983a564747970"
     "65a33c6638a573686170659102a464617461c410f168e388b5f8e43ef168e388b5f8f4bea17583a56474797065"
     "a33c6638a573686170659101a464617461c4080000000000805140a6785f74727565c0"),
    (Measurement(3, 0.06, np.array([1e-5, -2e-5]), np.array([70.0]), np.array([0.5])),
     "87a6736368656d61ab6d6561737572656d656e74a17609a16b03a174cb3faeb851eb851eb8a17983a564747970"
     "65a33c6638a573686170659102a464617461c410f168e388b5f8e43ef168e388b5f8f4bea17583a56474797065"
     "a33c6638a573686170659101a464617461c4080000000000805140a6785f7472756583a56474797065a33c6638"
     "a573686170659101a464617461c408000000000000e03f"),
    (Proposal(2, 3, 1, np.array([[150.0]]), -1.5, "SOLVED", 4, 2.5e-4),
     "de0010a6736368656d61a870726f706f73616ca17609a86167656e745f696402a16b03a17001a15583a5647479"
     "7065a33c6638a57368617065920101a464617461c4080000000000c06240a4636f7374cbbff8000000000000a6"
     "737461747573a6534f4c564544b1736f6c7665725f697465726174696f6e7304ac736f6c76655f74696d655f73"
     "cb3f30624dd2f1a9fca467726164c0a26764c0ad636f73745f6163636570746564cb0000000000000000a66773"
     "68696674c0a3657874c0a467657874c0"),
    (Proposal(2, 3, 1, np.array([[150.0]]), -1.5, "SOLVED", 4, 2.5e-4, np.array([[0.25]]),
              np.array([[[1.0], [-1.0]]]), -1.25, np.array([[0.5], [0.0]])),
     "de0010a6736368656d61a870726f706f73616ca17609a86167656e745f696402a16b03a17001a15583a5647479"
     "7065a33c6638a57368617065920101a464617461c4080000000000c06240a4636f7374cbbff8000000000000a6"
     "737461747573a6534f4c564544b1736f6c7665725f697465726174696f6e7304ac736f6c76655f74696d655f73"
     "cb3f30624dd2f1a9fca46772616483a56474797065a33c6638a57368617065920101a464617461c40800000000"
     "0000d03fa2676483a56474797065a33c6638a5736861706593010201a464617461c410000000000000f03f0000"
     "00000000f0bfad636f73745f6163636570746564cbbff4000000000000a667736869667483a56474797065a33c"
     "6638a57368617065920201a464617461c410000000000000e03f0000000000000000a3657874c0a467657874c0"),
    (Slice(2, 3, np.array([0.5, -1.0])),
     "85a6736368656d61a5736c696365a17609a86167656e745f696402a16b03a17483a56474797065a33c6638a573"
     "686170659102a464617461c410000000000000e03f000000000000f0bf"),
    (Slices(3, np.array([True, False]), np.array([0.5, 0.0, -1.0])),
     "85a6736368656d61a6736c69636573a17609a16b03a46861766583a56474797065a37c6231a573686170659102"
     "a464617461c4020100a17483a56474797065a33c6638a573686170659103a464617461c418000000000000e03f"
     "0000000000000000000000000000f0bf"),
    (Accepted(3, 0, np.array([[10.0], [20.0]]), np.array([True, False]), False),
     "88a6736368656d61a86163636570746564a17609a16b03a17000a15583a56474797065a33c6638a57368617065"
     "920201a464617461c41000000000000024400000000000003440a46c69766583a56474797065a37c6231a57368"
     "6170659102a464617461c4020100a4646f6e65c2a24755c0"),
    (Command(3, np.array([10.0, 20.0]), 2, True),
     "86a6736368656d61a7636f6d6d616e64a17609a16b03a17583a56474797065a33c6638a573686170659102a464"
     "617461c41000000000000024400000000000003440aa697465726174696f6e7302a9636f6e766572676564c3"),
    (Telemetry("step", 3, {"iterations": 2, "rms_m": 2.75e-05, "live": [1, 0], "note": "ok",
                           "agents": {"1": 0.5}}),
     "85a6736368656d61a974656c656d65747279a17609a46b696e64a473746570a16b03a46461746185aa69746572"
     "6174696f6e7302a5726d735f6dcb3efcd5f99c38b04ba46c697665920100a46e6f7465a26f6ba66167656e7473"
     "81a131cb3fe0000000000000"),
]


@pytest.mark.parametrize("msg,reference", REFERENCE_ENCODINGS,
                         ids=lambda v: type(v).__name__ if not isinstance(v, str) else "")
def test_encoding_is_byte_identical_to_the_stored_reference(msg, reference):
    assert msg.encode().hex() == reference
    assert decode(bytes.fromhex(reference), Limits.sizes_unknown()) == msg


def _hand_built(msg) -> bytes:
    """The documented wire map of a message, built here field by field, key order and all."""
    def arr(a):
        return None if a is None else {"dtype": a.dtype.str if a.dtype != bool else "|b1",
                                       "shape": list(a.shape), "data": a.tobytes()}
    def rows(a):                     # an array that goes as its non-zero rows
        if a is None:
            return None
        mask = (a != 0).any(axis=1)
        return {"shape": list(a.shape), "rows": arr(mask),
                "values": arr(a[mask]) if mask.any() else None}

    head = {"schema": msg.SCHEMA, "v": SCHEMA_VERSION}
    if isinstance(msg, Measurement):
        body = {"k": msg.k, "t": msg.t, "y": arr(msg.y), "u": arr(msg.u),
                "x_true": arr(msg.x_true)}
    elif isinstance(msg, Proposal):
        body = {"agent_id": msg.agent_id, "k": msg.k, "p": msg.p, "U": arr(msg.U),
                "cost": msg.cost, "status": msg.status, "solver_iterations": msg.solver_iterations,
                "solve_time_s": msg.solve_time_s, "grad": arr(msg.grad), "gd": arr(msg.gd),
                "cost_accepted": msg.cost_accepted, "gshift": arr(msg.gshift),
                "ext": rows(msg.ext), "gext": arr(msg.gext)}
    elif isinstance(msg, Slice):
        body = {"agent_id": msg.agent_id, "k": msg.k, "t": arr(msg.t)}
    elif isinstance(msg, Slices):
        body = {"k": msg.k, "have": arr(msg.have), "t": arr(msg.t)}
    elif isinstance(msg, Accepted):
        body = {"k": msg.k, "p": msg.p, "U": arr(msg.U), "live": arr(msg.live), "done": msg.done,
                "GU": arr(msg.GU)}
    elif isinstance(msg, Command):
        body = {"k": msg.k, "u": arr(msg.u), "iterations": msg.iterations,
                "converged": msg.converged}
    else:
        body = {"kind": msg.kind, "k": msg.k, "data": msg.data}
    return pack({**head, **body})


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_encoding_is_byte_identical_to_a_hand_built_map(msg):
    assert msg.encode() == _hand_built(msg)


def test_messages_are_frozen_and_own_their_arrays():
    y = np.zeros(12)
    m = Measurement(1, 0.02, y, np.zeros(6))
    y[0] = 1.0
    assert m.y[0] == 0.0
    with pytest.raises(ValueError):
        m.y[0] = 2.0
    with pytest.raises(AttributeError):
        m.k = 3  # type: ignore[misc]


def test_constructor_validates_with_value_errors():
    with pytest.raises(MessageError) as e:
        Measurement(-1, 0.0, np.zeros(12), np.zeros(6))
    assert e.value.kind == "negative-step" and isinstance(e.value, ValueError)
    with pytest.raises(MessageError, match="non-finite"):
        Command(1, np.array([0.0, np.nan]), 1, True)
    with pytest.raises(MessageError, match="step-range"):
        Proposal(1, 1, 0, np.zeros((2, 2)), 0.0, "solved", 0, 0.0)
    with pytest.raises(MessageError, match="type"):
        Accepted(1, 1, np.zeros((6, 2)), np.array([1, 0, 1]), False)  # ints, not bools
    with pytest.raises(MessageError, match="value"):
        Telemetry("bogus", 1, {})
    with pytest.raises(MessageError, match="type"):
        Command(1, np.ones(6, bool), 1, True)  # bools are not voltages
    with pytest.raises(MessageError, match="type"):
        Command(1, np.ones(6, complex), 1, True)
    with pytest.raises(MessageError, match="shape"):
        Proposal(1, 1, 1, np.zeros(2), 0.0, "solved", 0, 0.0)  # U must be (m_i, Nu)
    # numpy scalars / arrays / tuples in telemetry are normalised to msgpack types
    t = Telemetry("step", np.int64(2), {"a": np.float64(1.5), "b": np.arange(3),
                                        "c": (1, 2.5), "d": np.bool_(True)})
    assert t.k == 2 and t.data == {"a": 1.5, "b": [0, 1, 2], "c": [1, 2.5], "d": True}
    assert decode(t.encode(), LIMITS) == t


def test_proposal_fields_that_go_together_are_checked_by_constructor_and_decode():
    """gd, gshift and ext need grad, gshift and gext need gd, gext needs ext, and their shapes
    agree with U's: the one check of several fields, run by the constructor and by decode (also
    with unknown sizes). grad alone, or with ext, is a proposal whose products the coordinator
    forms from the shared G."""
    full = sample_messages()[-1]
    grad, gd, gshift, ext = full.grad, full.gd, full.gshift, full.ext
    for extra in [(grad, None, 0.0, None), (grad, None, 0.0, None, ext, None),
                  (grad, gd, 0.0, gshift, ext, None)]:
        extra = extra + (None,) * (6 - len(extra))
        p = Proposal(2, 5, 3, full.U, -12.5, "solved", 17, 2.5e-4, *extra)
        assert decode(p.encode(), LIMITS) == p
    for extra, kind in [((None, gd, 0.0, None), "value"),
                        ((None, None, 0.0, gshift), "value"),
                        ((grad, None, 0.0, gshift), "value"),
                        ((grad[:, :1], gd, 0.0, None), "shape"),
                        ((grad, gd, 0.0, gshift[:, :1]), "shape"),
                        ((grad, gd, 0.0, gshift, None, ext), "value"),
                        ((grad, None, 0.0, None, ext, ext), "value"),
                        ((None, None, 0.0, None, ext, None), "value"),
                        ((grad, gd, 0.0, gshift, ext[:, :1], ext[:, :1]), "shape")]:
        extra = extra + (None,) * (6 - len(extra))
        with pytest.raises(MessageError) as e:
            Proposal(2, 5, 3, full.U, -12.5, "solved", 17, 2.5e-4, *extra)
        assert e.value.kind == kind
        m = wire(full)
        for name, a in zip(("grad", "gd", "cost_accepted", "gshift", "ext", "gext"), extra):
            if not isinstance(a, np.ndarray):
                m[name] = a
            elif name == "ext":
                mask = (a != 0).any(axis=1)
                m[name] = {"shape": list(a.shape),
                           "rows": {"dtype": "|b1", "shape": [mask.size],
                                    "data": mask.tobytes()},
                           "values": {"dtype": "<f8", "shape": list(a[mask].shape),
                                      "data": np.ascontiguousarray(a[mask]).tobytes()}}
            else:
                m[name] = {"dtype": "<f8", "shape": list(a.shape),
                           "data": np.ascontiguousarray(a).tobytes()}
        assert reject_kind(pack(m), Limits.sizes_unknown()) == kind


def test_limits_are_validated():
    assert LIMITS.n_inputs == 6 and LIMITS.n_agents == 3 and LIMITS.agent_inputs(2) == 3
    with pytest.raises(LimitsError):
        Limits(12, 7, 3, (2, 3, 1), 2)  # sum mismatch
    with pytest.raises(LimitsError):
        Limits(12, 6, 2, (2, 3, 1), 2)  # length mismatch
    with pytest.raises(LimitsError):
        Limits(0, 6, 3, (2, 3, 1), 2)
    with pytest.raises(LimitsError):
        Limits(12, 6, 3, (2, 3, 1), 2, max_bytes=10)


# ------------------------------------------------------------------------ hostile inputs

def test_random_bytes_raise_only_decode_errors():
    rng = np.random.default_rng(1234)
    kinds: dict[str, int] = {}
    for i in range(4000):
        n = int(rng.integers(0, 300))
        payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if i % 4 == 0 and n:  # start with a map header so the map checks are exercised
            payload = bytes([0x80 | int(rng.integers(0, 16))]) + payload
        try:
            msg = decode(payload, LIMITS)
        except DecodeError as e:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
            continue
        pytest.fail(f"random bytes decoded into {msg!r}")
    assert "internal" not in kinds
    assert set(kinds) <= set(KINDS)
    assert kinds.get("not-msgpack", 0) > 1000


def test_mutated_valid_payloads_never_escape():
    """Flip, insert and delete bytes of valid payloads: either a valid message comes out
    (then it re-encodes to a decodable message) or DecodeError, never another exception."""
    rng = np.random.default_rng(99)
    base = [m.encode() for m in sample_messages()]
    seen: dict[str, int] = {}
    for _ in range(3000):
        b = bytearray(base[int(rng.integers(len(base)))])
        for _ in range(int(rng.integers(1, 4))):
            pos = int(rng.integers(len(b)))
            op = int(rng.integers(3))
            if op == 0:
                b[pos] = int(rng.integers(256))
            elif op == 1:
                b.insert(pos, int(rng.integers(256)))
            elif len(b) > 1:
                del b[pos]
        try:
            msg = decode(bytes(b), LIMITS)
        except DecodeError as e:
            seen[e.kind] = seen.get(e.kind, 0) + 1
            continue
        assert decode(msg.encode(), LIMITS) == msg
    assert "internal" not in seen
    assert len(seen) >= 6  # the mutations reach many different checks


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_truncated_and_padded_payloads(msg):
    b = msg.encode()
    for n in range(len(b)):
        assert reject_kind(b[:n]) == "not-msgpack"
    assert reject_kind(b + b"\x00") == "not-msgpack"


def test_envelope_errors():
    assert reject_kind("not bytes") == "type"  # type: ignore[arg-type]
    assert reject_kind(pack([1, 2, 3])) == "not-a-map"
    assert reject_kind(pack(5)) == "not-a-map"
    assert reject_kind(b"\x91" * 100_000) == "not-msgpack"  # nesting bomb
    assert reject_kind(b"\x81\x01\x02") == "not-msgpack"  # int map key
    assert reject_kind(b"\xa2\xff\xfe") == "not-msgpack"  # invalid UTF-8
    assert reject_kind(b"\xdd\xff\xff\xff\xff") == "not-msgpack"  # array claiming 4e9 items


@pytest.mark.parametrize("schema", ["foo", "", 3, None, b"proposal", "Proposal"])
def test_wrong_schema(schema):
    m = wire(PROP)
    m["schema"] = schema
    assert reject_kind(pack(m)) == "schema"


def test_missing_schema_and_expected_type():
    m = wire(PROP)
    del m["schema"]
    assert reject_kind(pack(m)) == "schema"
    assert reject_kind(PROP.encode(), expected=Accepted) == "schema"
    assert reject_kind(TEL.encode(), expected=Command) == "schema"


@pytest.mark.parametrize("v", [1, 2, 3, 0, -1, "4", 4.0, True, None])
def test_wrong_version(v):
    m = wire(CMD)
    m["v"] = v
    assert reject_kind(pack(m)) == "version"
    del m["v"]
    assert reject_kind(pack(m)) == "version"


@pytest.mark.parametrize("msg", [MEAS, PROP, ACC, CMD, TEL], ids=lambda m: type(m).__name__)
def test_missing_and_unknown_fields(msg):
    for name in wire(msg):
        if name in ("schema", "v"):
            continue
        m = wire(msg)
        del m[name]
        assert reject_kind(pack(m)) == "missing-field", name
    m = wire(msg)
    m["extra"] = 1
    assert reject_kind(pack(m)) == "unknown-field"


def tamper(msg, **changes) -> bytes:
    m = wire(msg)
    for name, value in changes.items():
        if "__" in name:  # array sub-field, e.g. U__shape
            field, sub = name.split("__")
            m[field][sub] = value
        else:
            m[name] = value
    return pack(m)


NAN = float("nan")
INF = float("inf")
F8 = lambda a: np.asarray(a, "<f8").tobytes()  # noqa: E731

HOSTILE = [
    # wrong types (str for k, float for ids, bool/int confusion)
    ("k str", MEAS, {"k": "5"}, "type"),
    ("k float", CMD, {"k": 5.0}, "type"),
    ("k bool", ACC, {"k": True}, "type"),
    ("k None", TEL, {"k": None}, "type"),
    ("k ext", CMD, {"k": msgpack.ExtType(5, b"x")}, "type"),
    ("id float", PROP, {"agent_id": 2.0}, "type"),
    ("id bool", PROP, {"agent_id": True}, "type"),
    ("p str", PROP, {"p": "3"}, "type"),
    ("done int", ACC, {"done": 1}, "type"),
    ("converged int", CMD, {"converged": 0}, "type"),
    ("iterations float", CMD, {"iterations": 15.0}, "type"),
    ("solver_iterations float", PROP, {"solver_iterations": 3.0}, "type"),
    ("t str", MEAS, {"t": "0.1"}, "type"),
    ("t bool", MEAS, {"t": False}, "type"),
    ("cost bool", PROP, {"cost": True}, "type"),
    ("cost list", PROP, {"cost": [1.0]}, "type"),
    ("status int", PROP, {"status": 0}, "type"),
    ("y list", MEAS, {"y": [0.0] * 12}, "type"),
    ("y None", MEAS, {"y": None}, "type"),
    ("data str", MEAS, {"y__data": "abc"}, "type"),
    ("shape str", MEAS, {"y__shape": "12"}, "type"),
    ("shape floats", MEAS, {"y__shape": [12.0]}, "type"),
    ("shape bool", MEAS, {"u__shape": [True]}, "type"),
    ("telemetry data list", TEL, {"data": [1, 2]}, "type"),
    ("telemetry kind int", TEL, {"kind": 1}, "type"),
    # dtypes
    ("y float32", MEAS, {"y__dtype": "<f4"}, "dtype"),
    ("y big endian", MEAS, {"y__dtype": ">f8"}, "dtype"),
    ("live as float", ACC, {"live__dtype": "<f8"}, "dtype"),
    ("U as bool", PROP, {"U__dtype": "|b1"}, "dtype"),
    # shapes
    ("y short", MEAS, {"y__shape": [11], "y__data": F8(np.zeros(11))}, "shape"),
    ("u long", MEAS, {"u__shape": [7], "u__data": F8(np.zeros(7))}, "shape"),
    ("x_true wrong", MEAS, {"x_true__shape": [8], "x_true__data": F8(np.zeros(8))}, "shape"),
    ("y 2-D", MEAS, {"y__shape": [12, 1]}, "shape"),
    ("U transposed", PROP, {"U__shape": [2, 3]}, "shape"),
    ("U of agent 1 for agent 2", PROP,
     {"U__shape": [2, 2], "U__data": F8(np.zeros((2, 2)))}, "shape"),
    ("U 1-D", PROP, {"U__shape": [6], "U__data": F8(np.zeros(6))}, "shape"),
    ("U more moves", ACC, {"U__shape": [6, 3], "U__data": F8(np.zeros((6, 3)))}, "shape"),
    ("live short", ACC, {"live__shape": [2], "live__data": b"\x01\x01"}, "shape"),
    ("bytes short", CMD, {"u__data": F8(np.zeros(5))}, "shape"),
    ("bytes long", CMD, {"u__data": F8(np.zeros(6)) + b"\x00"}, "shape"),
    ("huge shape, short data", ACC, {"U__shape": [2**40, 2**40]}, "shape"),
    ("negative dim", CMD, {"u__shape": [-6]}, "shape"),
    ("array extra key", CMD, {"u__order": "C"}, "unknown-field"),
    # non-finite values, in arrays and scalars
    ("y nan", MEAS, {"y__data": F8([0.0] * 11 + [NAN])}, "non-finite"),
    ("u inf", MEAS, {"u__data": F8([INF] + [0.0] * 5)}, "non-finite"),
    ("x_true -inf", MEAS, {"x_true__data": F8([0.0] * 6 + [-INF])}, "non-finite"),
    ("U nan", PROP, {"U__data": F8(np.full((3, 2), NAN))}, "non-finite"),
    ("accepted U inf", ACC, {"U__data": F8([INF] * 12)}, "non-finite"),
    ("command u nan", CMD, {"u__data": F8([NAN] * 6)}, "non-finite"),
    ("t nan", MEAS, {"t": NAN}, "non-finite"),
    ("t inf", MEAS, {"t": INF}, "non-finite"),
    ("cost nan", PROP, {"cost": NAN}, "non-finite"),
    ("cost -inf", PROP, {"cost": -INF}, "non-finite"),
    ("solve time inf", PROP, {"solve_time_s": INF}, "non-finite"),
    ("telemetry nan", TEL, {"data": {"rho": NAN}}, "non-finite"),
    ("telemetry list inf", TEL, {"data": {"rho": [1.0, INF]}}, "non-finite"),
    ("telemetry nested nan", TEL, {"data": {"a": {"b": NAN}}}, "non-finite"),
    # ids
    ("id 0", PROP, {"agent_id": 0}, "id-range"),
    ("id S+1", PROP, {"agent_id": 4}, "id-range"),
    ("id -1", PROP, {"agent_id": -1}, "id-range"),
    ("id huge", PROP, {"agent_id": 2**63}, "id-range"),
    # step and iteration numbers
    ("k -1", MEAS, {"k": -1}, "negative-step"),
    ("k min int64", CMD, {"k": -(2**63)}, "negative-step"),
    ("p -1", PROP, {"p": -1}, "negative-step"),
    ("accepted p -1", ACC, {"p": -1}, "negative-step"),
    ("iterations -1", CMD, {"iterations": -1}, "negative-step"),
    ("telemetry k -5", TEL, {"k": -5}, "negative-step"),
    ("k 2**40", MEAS, {"k": MAX_STEP}, "step-range"),
    ("k uint64 max", ACC, {"k": 2**64 - 1}, "step-range"),
    ("proposal p 0", PROP, {"p": 0}, "step-range"),
    ("p 10001", PROP, {"p": 10_001}, "step-range"),
    ("accepted p 10001", ACC, {"p": 10_001}, "step-range"),
    ("iterations 10001", CMD, {"iterations": 10_001}, "step-range"),
    # other values
    ("t negative", MEAS, {"t": -0.02}, "value"),
    ("solve time negative", PROP, {"solve_time_s": -1e-6}, "value"),
    ("solver_iterations negative", PROP, {"solver_iterations": -1}, "value"),
    ("status empty", PROP, {"status": ""}, "value"),
    ("status spaces", PROP, {"status": "so lved"}, "value"),
    ("status long", PROP, {"status": "x" * 33}, "value"),
    ("live byte 2", ACC, {"live__data": b"\x01\x02\x00"}, "value"),
    ("telemetry kind", TEL, {"kind": "iterations"}, "value"),
    ("telemetry long key", TEL, {"data": {"k" * 65: 1}}, "value"),
    ("telemetry empty key", TEL, {"data": {"": 1}}, "value"),
    ("telemetry nested twice", TEL, {"data": {"a": {"b": {"c": 1}}}}, "type"),
    ("telemetry list of bools", TEL, {"data": {"live": [True, False]}}, "type"),
    ("telemetry list of str", TEL, {"data": {"s": ["a"]}}, "type"),
    ("telemetry nested list", TEL, {"data": {"s": [[1.0]]}}, "type"),
    ("telemetry None", TEL, {"data": {"s": None}}, "type"),
    ("telemetry bin", TEL, {"data": {"s": b"\x00"}}, "type"),
    ("telemetry long list", TEL, {"data": {"s": [0.0] * 4097}}, "too-large"),
    ("telemetry many keys", TEL, {"data": {f"k{i}": i for i in range(257)}}, "too-large"),
    ("telemetry many items", TEL,
     {"data": {f"k{i}": [0] * 4000 for i in range(20)}}, "too-large"),
    ("telemetry long str", TEL, {"data": {"s": "x" * 1025}}, "too-large"),
]


@pytest.mark.parametrize("msg,changes,kind", [h[1:] for h in HOSTILE], ids=[h[0] for h in HOSTILE])
def test_hostile_fields(msg, changes, kind):
    assert reject_kind(tamper(msg, **changes)) == kind


def test_huge_declared_shape_allocates_nothing():
    """A message declaring a 2**40-element array with 48 bytes of data is rejected from the
    header alone, with known and with unknown sizes."""
    payload = tamper(CMD, u__shape=[2**40])
    tracemalloc.start()
    for limits in (LIMITS, Limits.sizes_unknown()):
        assert reject_kind(payload, limits) == "shape"
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 1_000_000


def test_payload_over_max_bytes_is_rejected_unread():
    small = Limits.for_partition(12, (2, 3, 1), 2, max_bytes=1024)
    assert reject_kind(b"\xc1" * 1025, small) == "too-large"  # not unpacked at all
    assert reject_kind(b"\xc1" * (DEFAULT_MAX_BYTES + 1)) == "too-large"
    big = Measurement(1, 0.0, np.zeros(12), np.zeros(6), np.zeros(7))
    ok = Limits.for_partition(12, (2, 3, 1), 2, max_bytes=len(big.encode()))
    assert decode(big.encode(), ok) == big
    tight = Limits.for_partition(12, (2, 3, 1), 2, max_bytes=len(big.encode()) - 1)
    assert reject_kind(big.encode(), tight) == "too-large"


def test_unknown_sizes_still_check_consistency():
    unknown = Limits.sizes_unknown()
    for msg in sample_messages():
        assert decode(msg.encode(), unknown) == msg
    assert reject_kind(tamper(CMD, u__data=F8(np.zeros(5))), unknown) == "shape"
    assert reject_kind(tamper(CMD, u__shape=[0], u__data=b""), unknown) == "shape"
    assert reject_kind(tamper(PROP, agent_id=5000), unknown) == "id-range"


# --------------------------------------------------------------- rejection counter, stale

def test_reject_counter_counts_and_logs_once_per_kind(caplog):
    counter = RejectCounter("agent-2")
    bad = [tamper(PROP, agent_id=9), b"\x00\x01", tamper(PROP, agent_id=0),
           tamper(MEAS, k=-1), b"\xc1", tamper(PROP, agent_id=4)]
    with caplog.at_level(logging.WARNING, logger="bus_schemas.messages"):
        results = [counter.decode(b, LIMITS, key="dmpc/agent/2/proposal") for b in bad]
        good = counter.decode(PROP.encode(), LIMITS, expected=Proposal)
    assert results == [None] * 6
    assert good == PROP
    assert counter.counts == {"id-range": 3, "not-msgpack": 2, "negative-step": 1}
    assert counter.total == 6 and counter["id-range"] == 3 and counter["schema"] == 0
    records = [r for r in caplog.records if r.name == "bus_schemas.messages"]
    assert len(records) == 3  # one per kind
    assert all(r.levelno == logging.WARNING for r in records)
    assert "agent-2" in records[0].getMessage() and "id-range" in records[0].getMessage()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="bus_schemas.messages"):
        counter.decode(TEL.encode(), LIMITS, expected=Proposal)  # a new kind: logged
        counter.decode(CMD.encode(), LIMITS, expected=Proposal)  # same kind: silent
    assert len(caplog.records) == 1 and counter["schema"] == 2 and counter.total == 8


def test_stale_filter():
    f = StaleFilter()
    assert f.latest(1) is None
    assert f.accept(1, 5, 1)
    assert not f.accept(1, 5, 1)  # duplicate
    assert f.accept(1, 5, 2)
    assert not f.accept(1, 5, 1)  # older iteration
    assert not f.accept(1, 4, 9)  # older step
    assert f.accept(2, 4, 9)  # other sources are separate
    assert f.is_fresh(1, 6, 0) and f.latest(1) == (5, 2)  # is_fresh does not record
    assert f.accept(1, 6, 0)
    assert f.latest(1) == (6, 0)
    f.forget(1)
    assert f.accept(1, 0, 0)
    # measurements: p defaults to 0
    assert f.accept("plant", 3) and not f.accept("plant", 3) and f.accept("plant", 4)
