"""Each role's Zenoh configuration, generated from one template: mutual TLS with the run's
keystore and a default-deny access control list by certificate common name.

`BusOptions.to_zenoh_config` (bus_schemas/zenoh_transport.py) builds the plain session
configuration (a user's ``--zenoh-config`` file first, then the explicit connect / listen /
mode / scouting options); when the options name a keystore (``keys`` + ``cert``),
`secure_config` then lays this template over it. This is the one place where a role's Zenoh
configuration is decided; put any further per-role setting (routing, timeouts, congestion
control) next to it here. What the template sets, whatever the file said:

- ``transport/link/protocols = ["tls"]``: no plain TCP (or UDP, QUIC …) link is accepted or
  opened, so gossip cannot link anybody over plain TCP either; every connect and listen
  endpoint must be ``tls/…`` (a ``tcp/…`` one is a `BusConfigError`, not silently dropped).
  A role given no listen endpoint listens on ``tls/127.0.0.1:0`` when it only connects to
  loopback endpoints (a run on one machine stays on loopback), else on ``tls/[::]:0``; so each
  role has its own listen endpoint and a user's file never makes every role bind one port.
- ``transport/link/tls``: the keystore's CA as the only root, the role's certificate and key
  for both the listening and the connecting side, ``enable_mtls = true`` (a peer without a
  certificate of this CA cannot even finish the handshake). ``verify_name_on_connect``
  (`verifies_server_names`) is true when the keystore names the run's hosts (`launch.py keys
  --host NAME`, in every certificate's subjectAltNames): a connecting side then also checks
  that the server's certificate names the address it reached. Otherwise it is false (the
  keystore names only localhost, and roles find each other by gossiped addresses): identity
  is the certificate's common name, checked by the ACL; a role says so once in its log
  (launcher/roles.py), not Zenoh once per link.
- ``access_control`` (`acl`): enabled, ``default_permission = "deny"``, both flows. Every
  node enforces it on every link (Zenoh applies the ACL per node and per transport; the remote
  side of a link is identified by its certificate's CN):

  | subject (CN)   | may send into this node (ingress)                                        |
  | -------------- | ------------------------------------------------------------------------ |
  | any role       | subscriber / liveliness-subscriber declarations and liveliness queries   |
  |                | on ``<ns>/**`` (reading the bus)                                          |
  | ``plant``      | put ``<ns>/plant/measurement``, ``<ns>/telemetry``; token               |
  |                | ``<ns>/alive/plant/0``                                                   |
  | ``coordinator``| put ``<ns>/coordinator/accepted``, ``<ns>/plant/command``,                |
  |                | ``<ns>/telemetry``; token ``<ns>/alive/coordinator/0``                   |
  | ``agent-i``    | put ``<ns>/agent/i/proposal``, ``<ns>/agent/i/estimate``; token          |
  |                | ``<ns>/alive/agent/i``                                                   |
  | ``monitor``    | only reading, plus its own presence token ``<ns>/alive/monitor/*``       |
  | ``launcher``   | everything on ``<ns>/**``: it is the run's router and forwards the       |
  |                | others' messages, each already checked on the router's own ingress       |

  Egress (what this node sends to a peer) is allowed on ``<ns>/**`` to every role.
  Anything else — another namespace, a key of another role, a certificate of another CA, a
  peer without a certificate — is denied.

A user's ``access_control`` section is replaced (the run's ACL is the template's) and a user's
TLS paths are overridden by the keystore's; every other setting of the file stays.
"""
from __future__ import annotations

import json

from . import keys as _keys
from .keystore import (COORDINATOR, DEFAULT_HOSTS, LAUNCHER, MONITOR, PLANT, Keystore,
                       KeystoreError, agent_cert)

SECURE_PROTOCOLS = ["tls"]
TLS_LOOPBACK_LISTEN = "tls/127.0.0.1:0"
TLS_ANY_LISTEN = "tls/[::]:0"

_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_ALL = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def _rule(rid, messages, key_exprs, flows=("ingress",)):
    return {"id": rid, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(key_exprs)}


def acl(namespace: str, n_agents: int) -> dict:
    """The run's ``access_control`` section (see the module docstring) for agents 1..n."""
    ns = _keys.validate_namespace(namespace)
    rules = [
        _rule("egress", _ALL, [f"{ns}/**"], flows=("egress",)),
        _rule("read", _READ, [f"{ns}/**"]),
        _rule("forward", _ALL, [f"{ns}/**"]),
        _rule("plant", ["put"], [_keys.measurement(ns), _keys.telemetry(ns)]),
        _rule("plant-token", ["liveliness_token"], [_keys.alive(ns, _keys.ROLE_PLANT, 0)]),
        _rule("coordinator", ["put"], [_keys.accepted(ns), _keys.command(ns),
                                       _keys.prior_slices_relayed(ns), _keys.telemetry(ns)]),
        _rule("coordinator-token", ["liveliness_token"],
              [_keys.alive(ns, _keys.ROLE_COORDINATOR, 0)]),
        _rule("monitor-token", ["liveliness_token"], [f"{ns}/alive/{_keys.ROLE_MONITOR}/*"]),
    ]
    every = [LAUNCHER, PLANT, COORDINATOR, MONITOR,
             *(agent_cert(i) for i in range(1, n_agents + 1))]
    subjects = [{"id": name, "cert_common_names": [name]} for name in every]
    policies = [
        {"id": "everyone", "rules": ["egress", "read"], "subjects": list(every)},
        {"id": "launcher", "rules": ["forward"], "subjects": [LAUNCHER]},
        {"id": "plant", "rules": ["plant", "plant-token"], "subjects": [PLANT]},
        {"id": "coordinator", "rules": ["coordinator", "coordinator-token"],
         "subjects": [COORDINATOR]},
        {"id": "monitor", "rules": ["monitor-token"], "subjects": [MONITOR]},
    ]
    for i in range(1, n_agents + 1):
        name = agent_cert(i)
        rules.append(_rule(name, ["put"], [_keys.proposal(ns, i), _keys.estimate(ns, i),
                                           _keys.prior_slice(ns, i)]))
        rules.append(_rule(f"{name}-token", ["liveliness_token"],
                           [_keys.alive(ns, _keys.ROLE_AGENT, i)]))
        policies.append({"id": name, "rules": [name, f"{name}-token"], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def file_listen_endpoints(config_file) -> list:
    """The listen endpoints a user's Zenoh config file names (none when it leaves Zenoh's
    default). `launch.py run` adds them to its own router's: they are where the operator wants
    the run reachable, so only the launcher listens there, never every role."""
    import zenoh

    from .zenoh_transport import BusConfigError

    if config_file is None:
        return []
    try:
        conf = zenoh.Config.from_file(str(config_file))
    except zenoh.ZError as e:
        raise BusConfigError(f"cannot load Zenoh config {str(config_file)!r}: {e}") from None
    return _endpoints(conf, "listen/endpoints") or []


def _endpoints(conf, key) -> list | None:
    """The endpoint list at ``key`` when it is a plain list (set by a file or an option);
    None when it is Zenoh's per-mode default."""
    value = json.loads(conf.get_json(key))
    return value if isinstance(value, list) else None


def _proto(ep: str) -> str:
    return ep.split("/", 1)[0]


def verifies_server_names(store: Keystore) -> bool:
    """Whether TLS links of a run with ``store`` check the server's name: when its
    certificates name hosts beyond the defaults (localhost, 127.0.0.1, ::1)."""
    return any(h not in DEFAULT_HOSTS for h in store.manifest.get("hosts", ()))


def secure_config(conf, options):
    """Lay the template over the plain configuration ``conf`` (a zenoh.Config built from
    ``options``: a BusOptions with ``keys`` and ``cert``) and return it."""
    from .zenoh_transport import LOOPBACK_LISTEN, BusConfigError, is_loopback_endpoint

    try:
        store = Keystore(options.keys, open_keys_ok=options.open_keys_ok)
        cert_file, key_file = store.files(options.cert)
    except KeystoreError as e:
        raise BusConfigError(str(e)) from None
    connect = _endpoints(conf, "connect/endpoints") or []
    listen = _endpoints(conf, "listen/endpoints")
    if listen == [LOOPBACK_LISTEN] and not options.listen:      # the transport's own default
        listen = None
    for what, eps in (("connect", connect), ("listen", listen or [])):
        plain = [ep for ep in eps if _proto(ep) not in SECURE_PROTOCOLS]
        if plain:
            raise BusConfigError(
                f"{what} endpoint {plain[0]!r}: a run with a keystore links over TLS only; "
                f"use tls/{plain[0].split('/', 1)[-1]} (or --insecure for plain TCP)")
    if not listen:        # a role of a run on one machine stays on its loopback
        loopback = bool(connect) and all(map(is_loopback_endpoint, connect))
        listen = [TLS_LOOPBACK_LISTEN if loopback else TLS_ANY_LISTEN]
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("transport/link/protocols", json.dumps(SECURE_PROTOCOLS))
    tls = {"root_ca_certificate": str(store.ca_file),
           "listen_certificate": str(cert_file), "listen_private_key": str(key_file),
           "connect_certificate": str(cert_file), "connect_private_key": str(key_file),
           "enable_mtls": True, "verify_name_on_connect": verifies_server_names(store)}
    for k, v in tls.items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    conf.insert_json5("access_control", json.dumps(acl(options.namespace, store.n_agents)))
    return conf


# ----------------------------------------------------------------- links: timeouts, lease, queues
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
REALTIME_LEASE_MS = 1000          # zenoh's default is 10 000
DEFAULT_LEASE_MS = 10000
CONTROL_QUEUE = "interactive_high"  # the priority of the control keys (zenoh_transport.publisher_qos)
CONTROL_QUEUE_BATCHES = 16        # zenoh's default is 2 (its maximum 16)


def _unset(conf, key) -> bool:
    return json.loads(conf.get_json(key)) is None


def _shared_memory_unconfigured(options) -> bool:
    """Whether the user's Zenoh file (if any) leaves shared memory to Zenoh's default."""
    if options.config_file is None:
        return True
    with open(options.config_file, encoding="utf-8", errors="replace") as f:
        return "shared_memory" not in f.read()


def link_settings(conf, options):
    """How a role's links come, go and come back; a user's file wins where it says.

    - connecting: Zenoh's own connect timeout needs every endpoint of a peer, so a peer or
      router retries in the background for ever and `ZenohTransport` waits for *one* link
      (``--connect-timeout``); a client (which only ever links to one router) uses Zenoh's
      timeout. Retries every 0.25 s, backing off to 1 s (Zenoh: 1 s to 4 s): a host that comes
      back after a partition is linked again within about a second, without any restart;
    - ``--clock realtime``: a lease of 1 s (Zenoh: 10 s; keep-alives every 0.25 s): a link
      that hears nothing for 1 s is closed, so a cut-off peer's liveliness token disappears
      and the coordinator drops its agents by the failure policy (and the plant applies its
      coordinator-loss policy) instead of waiting on them every step. Not with ``--clock sim``,
      whose restart drill pauses the plant (SIGSTOP) for as long as an agent takes to start;
    - the control keys' queue (priority interactive_high) holds 16 batches per link instead
      of 2, so that a burst of the loop's messages to one peer is never dropped while the
      link is healthy (real time drops messages only for a link that is really stuck);
    - Zenoh's shared-memory transport off (``transport/shared_memory/enabled = false``, unless
      the user's file sets ``shared_memory``): by default Zenoh copies every put over 3 kB (a
      proposal is 12 kB) into a 16 MiB pool that each process allocates and locks (mlock) at its
      first large put — the six agents did so in step 0, whose first iterations took 40–60 ms
      instead of 5–15 and in real time ended on the step budget with no iteration (about five
      deadline misses per run, docs/performance.md); and off, every message goes over
      the role's TLS links, where the ACL checks it;
    - without multicast scouting, no scouting delay (``scouting/delay = 0``, and the opening
      waits for neither scouted peers nor their declarations: ``open/return_conditions``;
      Zenoh: 500 ms, which every session's opening waited, the launcher's and each role's, on
      the way to a run's step 0): such a session links to its --connect endpoints
      (`ZenohTransport` waits for one link), and to the peers gossip names in the background;
      a role waits for the others' liveliness tokens anyway.
    """
    if options.connect:
        if _unset(conf, "connect/timeout_ms"):
            client = options.mode == "client"
            timeout = (int(1000 * options.connect_timeout_s) or -1) if client else -1
            conf.insert_json5("connect/timeout_ms", json.dumps(timeout))
            if _unset(conf, "connect/exit_on_failure"):
                conf.insert_json5("connect/exit_on_failure", json.dumps(client))
    if _unset(conf, "connect/retry"):
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    if options.realtime and json.loads(conf.get_json("transport/link/tx/lease")) == DEFAULT_LEASE_MS:
        conf.insert_json5("transport/link/tx/lease", json.dumps(REALTIME_LEASE_MS))
    if _shared_memory_unconfigured(options):
        conf.insert_json5("transport/shared_memory/enabled", "false")
    if not options.multicast_scouting and _unset(conf, "scouting/delay"):
        conf.insert_json5("scouting/delay", "0")
        for cond in ("connect_scouted", "declares"):
            if _unset(conf, f"open/return_conditions/{cond}"):
                conf.insert_json5(f"open/return_conditions/{cond}", "false")
    size_key = f"transport/link/tx/queue/size/{CONTROL_QUEUE}"
    if json.loads(conf.get_json(size_key)) == 2:
        conf.insert_json5(size_key, json.dumps(CONTROL_QUEUE_BATCHES))
    return conf
