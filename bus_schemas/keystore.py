"""The run's keystore: one certificate authority and one key + certificate per role
(`python launch.py keys --out DIR`).

Every process of a run proves who it is with a certificate signed by the keystore's CA, whose
common name (CN) is its role: ``launcher`` (the launcher's own router session), ``plant``,
``coordinator``, ``agent-1`` … ``agent-S`` and ``monitor``. Zenoh's mutual TLS lets only
holders of such a certificate link to a role, and its access control grants each CN exactly the
keys it may publish (bus_schemas/zenoh_config.py).

Layout of DIR (created 0700; private keys 0600)::

    keystore.json        format, roles, CA fingerprint, validity
    ca.pem               the CA certificate: every host needs it
    ca.key               the CA's private key: keep it on the operator's machine, never deploy
    <role>.pem <role>.key   one pair per role: deploy only to the host that runs that role

Keys are ECDSA P-256 (fast handshakes), made with the ``cryptography`` library; certificates
carry the role in the CN, serverAuth + clientAuth (every role both listens and connects) and
subjectAltNames localhost, 127.0.0.1, ::1 plus the ``--host`` names given, so that Zenoh's
``verify_name_on_connect`` can be turned on for deployments whose hosts are named.

`Keystore(DIR)` loads and checks a keystore as TLS would, and its keys as ssh does (files
present, the CA certificate and each role's inside their validity, certificates issued by its
CA, CN = role, the key matching the certificate, a private key readable by nobody but its owner
unless ``open_keys_ok`` (``--force``)); a problem is a `KeystoreError` with one clear line.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import ipaddress
import json
import os
import re
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

FORMAT = 1
MANIFEST = "keystore.json"
LAUNCHER = "launcher"
PLANT = "plant"
COORDINATOR = "coordinator"
MONITOR = "monitor"
DEFAULT_DAYS = 365
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")
_AGENT_RE = re.compile(r"^agent-([1-9][0-9]{0,3})$")


class KeystoreError(ValueError):
    """A keystore that is missing, incomplete, inconsistent or expired; the message says why."""


def agent_cert(i: int) -> str:
    """The certificate (and CN) name of agent ``i``."""
    return f"agent-{int(i)}"


def role_names(n_agents: int) -> list[str]:
    """Every certificate name of a run with ``n_agents`` agents."""
    return [LAUNCHER, PLANT, COORDINATOR, *(agent_cert(i) for i in range(1, n_agents + 1)),
            MONITOR]


def cert_name_for(role: str, agent_id: int | None = None) -> str:
    """The certificate a process of ``role`` uses: "agent" + id → "agent-<id>"; "run" (the
    launcher) → "launcher"; otherwise the role itself."""
    if role == "agent":
        if agent_id is None:
            raise KeystoreError("an agent's certificate needs its --id")
        return agent_cert(agent_id)
    if role == "run":
        return LAUNCHER
    return role


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _san(hosts) -> x509.SubjectAlternativeName:
    names = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _write(path: Path, data: bytes, private: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _pem_key(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def fingerprint(cert: x509.Certificate) -> str:
    return hashlib.sha256(cert.public_bytes(serialization.Encoding.DER)).hexdigest()


def create_keystore(out, n_agents: int, *, hosts=(), days: int = DEFAULT_DAYS,
                    keep_ca_key: bool = True, overwrite: bool = False) -> "Keystore":
    """Make a CA and one key + certificate per role of a run with ``n_agents`` agents in
    ``out``; returns the loaded `Keystore`. ``hosts``: extra subjectAltNames (names or IP
    addresses of the hosts the roles run on). ``keep_ca_key=False`` (the launcher's ephemeral
    keystore) forgets the CA key once the certificates are signed, so nothing more can ever be
    issued by it. An existing keystore in ``out`` is refused unless ``overwrite``."""
    if not isinstance(n_agents, int) or not 1 <= n_agents <= 9999:
        raise KeystoreError(f"--agents must be 1..9999, got {n_agents!r}")
    if not isinstance(days, int) or days < 1:
        raise KeystoreError(f"--days must be a positive integer, got {days!r}")
    out = Path(out)
    if (out / MANIFEST).exists() and not overwrite:
        raise KeystoreError(f"{out} already holds a keystore ({MANIFEST}); choose another "
                            "directory (a keystore is never overwritten)")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    now = _now()
    not_before, not_after = now - _dt.timedelta(minutes=5), now + _dt.timedelta(days=days)
    ca_key = _key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "reflector-dmpc run CA"),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "reflector-dmpc")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(not_before).not_valid_after(not_after)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                         critical=False)
          .sign(ca_key, hashes.SHA256()))
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM), private=False)
    if keep_ca_key:
        _write(out / "ca.key", _pem_key(ca_key), private=True)
    all_hosts = list(dict.fromkeys([*DEFAULT_HOSTS, *hosts]))
    roles = role_names(n_agents)
    for role in roles:
        key = _key()
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
                .issuer_name(ca.subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(not_before).not_valid_after(not_after)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False,
                                             crl_sign=False, content_commitment=False,
                                             key_encipherment=False, data_encipherment=False,
                                             key_agreement=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .add_extension(_san(all_hosts), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                    ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(out / f"{role}.key", _pem_key(key), private=True)
        _write(out / f"{role}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)
    manifest = {"format": FORMAT, "agents": n_agents, "roles": roles,
                "ca_sha256": fingerprint(ca), "hosts": all_hosts,
                "not_after": not_after.isoformat(), "ca_key_kept": keep_ca_key}
    _write(out / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode(), private=False)
    return Keystore(out)


class Keystore:
    """A keystore directory made by `create_keystore` (checked on load, see the module
    docstring). A host may hold only the CA certificate and its own role's pair: roles are
    checked when asked for (`files`), not all at once."""

    def __init__(self, path, open_keys_ok: bool = False):
        self.path = Path(path)
        self.open_keys_ok = open_keys_ok
        if not self.path.is_dir():
            raise KeystoreError(f"keystore {self.path} does not exist (make one with "
                                f"`python launch.py keys --out {self.path}`)")
        try:
            self.manifest = json.loads((self.path / MANIFEST).read_text())
        except OSError:
            raise KeystoreError(f"{self.path} is not a keystore: no readable {MANIFEST}") \
                from None
        except json.JSONDecodeError as e:
            raise KeystoreError(f"{self.path / MANIFEST} is not valid JSON: {e}") from None
        if not isinstance(self.manifest, dict) or self.manifest.get("format") != FORMAT:
            raise KeystoreError(f"{self.path / MANIFEST}: unknown keystore format")
        self.ca_file = self.path / "ca.pem"
        self.ca = self._load_cert(self.ca_file)
        if fingerprint(self.ca) != self.manifest.get("ca_sha256"):
            raise KeystoreError(f"{self.ca_file} is not the CA this keystore was made with "
                                "(fingerprint differs from keystore.json)")
        _check_validity(self.path, self.ca_file.name, self.ca)
        self._checked: dict = {}

    @property
    def n_agents(self) -> int:
        return int(self.manifest.get("agents", 0))

    @property
    def roles(self) -> list:
        return list(self.manifest.get("roles", []))

    def _load_cert(self, path: Path) -> x509.Certificate:
        try:
            return x509.load_pem_x509_certificate(path.read_bytes())
        except OSError:
            raise KeystoreError(f"keystore {self.path}: {path.name} is missing") from None
        except ValueError as e:
            raise KeystoreError(f"keystore {self.path}: {path.name} is not a PEM certificate "
                                f"({e})") from None

    def files(self, name: str) -> tuple[Path, Path]:
        """(certificate, private key) of certificate ``name`` ("plant", "agent-3", …), checked:
        issued by this keystore's CA, CN = name, the key matches, valid now."""
        if name in self._checked:
            return self._checked[name]
        cert_file, key_file = self.path / f"{name}.pem", self.path / f"{name}.key"
        if not cert_file.exists():
            known = ", ".join(self.roles) or "none"
            raise KeystoreError(f"keystore {self.path} has no certificate for {name!r} "
                                f"(it holds: {known})")
        cert = self._load_cert(cert_file)
        try:
            cert.verify_directly_issued_by(self.ca)
        except (ValueError, TypeError, Exception) as e:   # InvalidSignature is not a ValueError
            raise KeystoreError(f"keystore {self.path}: {cert_file.name} was not issued by its "
                                f"ca.pem ({type(e).__name__})") from None
        cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
        if cns != [name]:
            raise KeystoreError(f"keystore {self.path}: {cert_file.name} has common name "
                                f"{cns}, not {name!r}")
        _check_validity(self.path, cert_file.name, cert)
        try:
            mode = key_file.stat().st_mode & 0o777
            key = serialization.load_pem_private_key(key_file.read_bytes(), password=None)
        except OSError:
            raise KeystoreError(f"keystore {self.path}: {key_file.name} is missing (a host "
                                f"needs the key of the role it runs)") from None
        except (ValueError, TypeError) as e:
            raise KeystoreError(f"keystore {self.path}: {key_file.name} is not an unencrypted "
                                f"PEM private key ({e})") from None
        if mode & 0o077 and not self.open_keys_ok:
            raise KeystoreError(f"keystore {self.path}: {key_file.name} is readable by others "
                                f"(mode {mode:04o}); a private key must be readable by its owner "
                                f"only: chmod 600 {key_file} (or --force to use it anyway)")
        pub = serialization.PublicFormat.SubjectPublicKeyInfo
        if (key.public_key().public_bytes(serialization.Encoding.PEM, pub)
                != cert.public_key().public_bytes(serialization.Encoding.PEM, pub)):
            raise KeystoreError(f"keystore {self.path}: {key_file.name} does not belong to "
                                f"{cert_file.name}")
        self._checked[name] = (cert_file, key_file)
        return cert_file, key_file


def _check_validity(path: Path, name: str, cert: x509.Certificate) -> None:
    """KeystoreError unless ``cert`` is valid now (as TLS checks every certificate of the
    chain, the CA's too)."""
    now = _now()
    if now < cert.not_valid_before_utc:
        raise KeystoreError(f"keystore {path}: {name} is not valid yet (from "
                            f"{cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC; is this host's clock "
                            "right?)")
    if now > cert.not_valid_after_utc:
        raise KeystoreError(f"keystore {path}: {name} expired on "
                            f"{cert.not_valid_after_utc:%Y-%m-%d}; make a new keystore")
