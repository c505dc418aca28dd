"""The clinic's certificate authority: one CA, one certificate per table, robot, supervisor screen
and router, for Zenoh over mutually authenticated TLS.

A folder holds ``ca.pem`` / ``ca.key`` and ``<name>.pem`` / ``<name>.key`` per certificate (keys
0600, the folder 0700), plus ``certs.json``, the registry of each name's role (and a robot's
table), which the router's access control is generated from (:mod:`.acl`). A certificate's
common name is its name: a table's is its ``table_id``, the name the router's rules match.
Keys are ECDSA P-256 (rustls, Zenoh's TLS, accepts them in PKCS#8 PEM).
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, get_args

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CertRole = Literal["table", "robot", "supervisor", "router"]
ROLES: tuple[str, ...] = get_args(CertRole)
REGISTRY = "certs.json"
CA_DAYS = 3650
DEFAULT_DAYS = 365
EXPIRY_WARNING_DAYS = 30
_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_HOST_RE = re.compile(r"^[A-Za-z0-9.\-]{1,253}$")


class CertError(ValueError):
    """A certificate operation that cannot be done; the message names the file or the name."""


@dataclass(frozen=True, slots=True)
class CertInfo:
    """One issued certificate as the registry and its PEM describe it."""

    name: str
    role: str
    table: str | None  # a robot's table (None for the other roles)
    hosts: tuple[str, ...]
    serial: str
    not_after: str  # ISO time, UTC

    def days_left(self, *, now: _dt.datetime | None = None) -> float:
        end = _dt.datetime.fromisoformat(self.not_after)
        return (end - (now or _dt.datetime.now(_dt.timezone.utc))).total_seconds() / 86400.0


def default_certs_dir() -> Path:
    """``$GAZETABLE_CONFIG_DIR/certs``, else ``/etc/gazetable/certs`` as root, else
    ``~/.config/gazetable/certs``."""
    env = os.environ.get("GAZETABLE_CONFIG_DIR")
    if env:
        return Path(env) / "certs"
    if os.geteuid() == 0:
        return Path("/etc/gazetable/certs")
    xdg = os.environ.get("XDG_CONFIG_HOME")
    return (Path(xdg) if xdg else Path.home() / ".config") / "gazetable" / "certs"


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` readable by the owner only (created 0600, never world-readable on the way)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


class ClinicCA:
    """The CA and registry in ``folder``; :meth:`init` creates them, the rest needs them."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    @property
    def ca_cert_path(self) -> Path:
        return self.folder / "ca.pem"

    def cert_path(self, name: str) -> Path:
        return self.folder / f"{name}.pem"

    def key_path(self, name: str) -> Path:
        return self.folder / f"{name}.key"

    # -- the CA ------------------------------------------------------------------------------
    def init(self, *, clinic: str = "gazetable clinic", days: int = CA_DAYS) -> Path:
        """Create the CA (refuses to overwrite one); returns the CA certificate's path."""
        if self.ca_cert_path.exists() or (self.folder / "ca.key").exists():
            raise CertError(f"{self.folder}: a clinic CA exists already (ca.pem); issue certificates with it")
        self.folder.mkdir(parents=True, exist_ok=True)
        os.chmod(self.folder, 0o700)
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{clinic} CA"),
                          x509.NameAttribute(NameOID.ORGANIZATION_NAME, clinic)])
        now = _now()
        usage = x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                              key_encipherment=False, data_encipherment=False, key_agreement=False,
                              encipher_only=False, decipher_only=False)
        cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(now - _dt.timedelta(minutes=5))
                .not_valid_after(now + _dt.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(usage, critical=True)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .sign(key, hashes.SHA256()))
        _write_private(self.folder / "ca.key", _key_pem(key))
        _write_public(self.ca_cert_path, cert.public_bytes(serialization.Encoding.PEM))
        self._save_registry({})
        return self.ca_cert_path

    def _ca(self) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
        try:
            cert = x509.load_pem_x509_certificate(self.ca_cert_path.read_bytes())
            key = serialization.load_pem_private_key((self.folder / "ca.key").read_bytes(), password=None)
        except FileNotFoundError as exc:
            raise CertError(f"{self.folder}: no clinic CA here ({Path(exc.filename).name} missing); "
                            "run `gazetable certs init` first") from None
        except ValueError as exc:
            raise CertError(f"{self.folder}: the CA files are not PEM ({exc})") from None
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise CertError(f"{self.folder}/ca.key: expected an EC key")
        return cert, key

    # -- issuing -----------------------------------------------------------------------------
    def issue(self, name: str, *, role: str, table: str | None = None, hosts: tuple[str, ...] = (),
              days: int = DEFAULT_DAYS, replace: bool = False, valid_from: _dt.datetime | None = None) -> CertInfo:
        """A certificate and key for ``name`` (its common name), signed by the CA.

        Args:
            role: table, robot, supervisor or router (the router's access control follows it).
            table: a robot's table id (required for robots, refused for the others).
            hosts: DNS names or IP addresses it serves under (a router's, or a table that listens
                for its robot on the network); they become subject alternative names.
            days: validity (negative: an already expired certificate, for tests of refusal).
            replace: overwrite an existing certificate of that name (renewal).
            valid_from: the start of validity (default: five minutes ago).
        """
        if not _NAME_RE.match(name) or name in ("ca", "certs"):
            raise CertError(f"certificate name {name!r}: use 1-64 letters, digits, '-' or '_' (not 'ca')")
        if role not in ROLES:
            raise CertError(f"certificate {name}: role {role!r} is not one of {', '.join(ROLES)}")
        if (role == "robot") != (table is not None):
            raise CertError(f"certificate {name}: " + ("a robot needs --table, the table it serves" if role == "robot"
                                                       else f"--table is for robots, not a {role}"))
        if table is not None and not _NAME_RE.match(table):
            raise CertError(f"certificate {name}: table {table!r} is not a table id")
        registry = self._registry()
        if name in registry and not replace:
            raise CertError(f"certificate {name} exists already (role {registry[name]['role']}); "
                            "use `gazetable certs renew` to replace it")
        ca_cert, ca_key = self._ca()
        key = ec.generate_private_key(ec.SECP256R1())
        start = valid_from or (_now() - _dt.timedelta(minutes=5))
        end = start + _dt.timedelta(days=days) if days > 0 else _now() + _dt.timedelta(days=days)
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                             x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role)])
        cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(ca_cert.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(min(start, end - _dt.timedelta(minutes=1))).not_valid_after(end)
                .add_extension(x509.SubjectAlternativeName(_alt_names(name, hosts)), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(self.key_path(name), _key_pem(key))
        _write_public(self.cert_path(name), cert.public_bytes(serialization.Encoding.PEM))
        info = CertInfo(name=name, role=role, table=table, hosts=tuple(hosts), serial=f"{cert.serial_number:x}",
                        not_after=cert.not_valid_after_utc.isoformat())
        registry[name] = {k: v for k, v in asdict(info).items() if k != "name"}
        self._save_registry(registry)
        return info

    def renew(self, name: str, *, days: int = DEFAULT_DAYS) -> CertInfo:
        """A new key and certificate for ``name`` with the same role, table and hosts."""
        info = self.get(name)
        return self.issue(name, role=info.role, table=info.table, hosts=info.hosts, days=days, replace=True)

    # -- the registry ------------------------------------------------------------------------
    def get(self, name: str) -> CertInfo:
        registry = self._registry()
        if name not in registry:
            raise CertError(f"no certificate {name!r} in {self.folder / REGISTRY} (have {sorted(registry)})")
        return _info(name, registry[name])

    def list(self) -> list[CertInfo]:
        return [_info(n, d) for n, d in sorted(self._registry().items())]

    def _registry(self) -> dict[str, dict[str, object]]:
        path = self.folder / REGISTRY
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CertError(f"{self.folder}: no clinic CA here ({REGISTRY} missing); run `gazetable certs init` "
                            "first") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise CertError(f"{path}: cannot read the certificate registry ({exc})") from None
        if not isinstance(data, dict) or not isinstance(data.get("certs"), dict):
            raise CertError(f"{path}: expected {{\"certs\": {{name: {{role, ...}}}}}}")
        return data["certs"]

    def _save_registry(self, certs: dict[str, dict[str, object]]) -> None:
        _write_public(self.folder / REGISTRY, json.dumps({"certs": certs}, indent=2).encode("utf-8"))


def _info(name: str, d: dict[str, object]) -> CertInfo:
    table = d.get("table")
    return CertInfo(name=name, role=str(d.get("role")), table=None if table is None else str(table),
                    hosts=tuple(str(h) for h in d.get("hosts") or ()), serial=str(d.get("serial", "")),
                    not_after=str(d.get("not_after", "")))


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _alt_names(name: str, hosts: tuple[str, ...]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = [x509.DNSName(name)]
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not _HOST_RE.match(h):
                raise CertError(f"host {h!r} is neither an IP address nor a DNS name") from None
            out.append(x509.DNSName(h))
    return out


def cert_summary(path: str | Path) -> tuple[str, _dt.datetime]:
    """A PEM certificate's common name and end of validity (UTC); CertError naming the file."""
    p = Path(path)
    try:
        cert = x509.load_pem_x509_certificate(p.read_bytes())
    except OSError as exc:
        raise CertError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise CertError(f"{p}: not a PEM certificate ({exc})") from None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return (str(names[0].value) if names else ""), cert.not_valid_after_utc


def node_cert_problems(*, ca: str | Path, cert: str | Path, key: str | Path,
                       common_name: str | None = None) -> list[str]:
    """Why a node's TLS files cannot work (unreadable, not signed by the CA, a key of another
    certificate, expired, another common name), one line each; [] when they can."""
    try:
        ca_cert = x509.load_pem_x509_certificate(Path(ca).read_bytes())
        own = x509.load_pem_x509_certificate(Path(cert).read_bytes())
    except OSError as exc:
        return [f"{exc.filename}: cannot read ({exc.strerror or exc})"]
    except ValueError as exc:
        return [f"{ca} / {cert}: not a PEM certificate ({exc})"]
    problems: list[str] = []
    try:
        own.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        problems.append(f"{cert}: not signed by the clinic CA {ca}")
    try:
        private = serialization.load_pem_private_key(Path(key).read_bytes(), password=None)
    except OSError as exc:
        problems.append(f"{key}: cannot read ({exc.strerror or exc})")
    except (ValueError, TypeError) as exc:
        problems.append(f"{key}: not an unencrypted PEM private key ({exc})")
    else:
        pub = serialization.PublicFormat.SubjectPublicKeyInfo
        if private.public_key().public_bytes(serialization.Encoding.PEM, pub) != \
                own.public_key().public_bytes(serialization.Encoding.PEM, pub):
            problems.append(f"{key}: not the key of {cert}")
        if Path(key).stat().st_mode & 0o077:
            problems.append(f"{key}: readable by others (mode {Path(key).stat().st_mode & 0o777:o}); chmod 600")
    now = _now()
    if own.not_valid_after_utc <= now:
        problems.append(f"{cert}: expired on {own.not_valid_after_utc:%Y-%m-%d}; renew it (gazetable certs renew)")
    elif own.not_valid_before_utc > now:
        problems.append(f"{cert}: not valid before {own.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
    cn, _ = cert_summary(cert)
    if common_name is not None and cn != common_name:
        problems.append(f"{cert}: its common name is {cn!r}, not this table's id {common_name!r}; the router "
                        f"would refuse its publications (issue one with `gazetable certs issue {common_name}`)")
    return problems
