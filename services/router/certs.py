"""`coaegis certs DIR`: a development CA, per-role certificates, passwords and client configs.

Writes, into DIR:

| file | what | who needs it |
|---|---|---|
| `ca.crt` | the development CA certificate | the router (the clients have it inline) |
| `ca.key` | the CA's private key (0600) | nobody but you: keep it off the cluster |
| `router.crt`, `router.key` | the router's server certificate (SAN: `--host` names/addresses) | the router |
| `ROLE.crt`, `ROLE.key` | a client certificate per role (CN = role) for mTLS | (inlined in `ROLE.json5`) |
| `passwords.txt` | the router's `user:password` dictionary (0600) | the router |
| `ROLE.json5` | the role's client config (0600): CA, certificate, key, user, password, retry | that role |

ROLE is each of learner, optimiser, worker, monitor. A ROLE.json5 is self-contained (the CA,
the certificate and the key are inline, base64) and makes the client retry until the router is
up; copy it to each machine that runs the role. A service gets its role through
`--zenoh-config DIR/ROLE.json5`. Passwords are random; every
secret file is written with mode 0600. This is a development CA: production users bring
their own certificates and write the same JSON5 keys (docs/deploy.md).
"""

from __future__ import annotations

import argparse
import base64
import datetime as dt
import ipaddress
import json
import os
import secrets
import sys
from pathlib import Path

ROLES = ("learner", "optimiser", "worker", "monitor")
DEFAULT_HOSTS = ("router", "localhost", "127.0.0.1", "::1")
# Client sessions wait for the router forever (a worker may start before the router) and retry
# with a backoff: 0.5 s, 1 s, 2 s, then every 4 s.
CONNECT_RETRY = {"timeout_ms": -1, "exit_on_failure": False,
                 "retry": {"period_init_ms": 500, "period_max_ms": 4000, "period_increase_factor": 2}}


def _write(path: Path, data: bytes, secret: bool) -> None:
    """Create `path` with its final mode from the start (never briefly world-readable)."""
    mode = 0o600 if secret else 0o644
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, mode)  # umask may have removed bits
    os.replace(tmp, path)


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _san(hosts) -> list:
    from cryptography import x509

    out = []
    for host in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            out.append(x509.DNSName(host))
    return out


def _issue(ca_key, ca_cert, name: str, key, days: int, server_hosts=None):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = dt.datetime.now(dt.timezone.utc)
    usages = [ExtendedKeyUsageOID.SERVER_AUTH] if server_hosts else [ExtendedKeyUsageOID.CLIENT_AUTH]
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                                        x509.NameAttribute(NameOID.ORGANIZATION_NAME, "coaegis")]))
               .issuer_name(ca_cert.subject)
               .public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(minutes=5))
               .not_valid_after(now + dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, content_commitment=False,
                                            data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                            crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
               .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
               .add_extension(x509.SubjectAlternativeName(_san(server_hosts or [name])), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False))
    return builder.sign(ca_key, hashes.SHA256())


def _ca(days: int):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _key()
    now = dt.datetime.now(dt.timezone.utc)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "coaegis development CA"),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "coaegis")])
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, content_commitment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def client_config(role: str, password: str, ca_pem: bytes, cert_pem: bytes, key_pem: bytes) -> str:
    """A role's Zenoh client config: TLS (root CA, mTLS certificate and key inline), user/password,
    connect retry forever. Mode and endpoints are set by the service's command line."""
    b64 = lambda data: base64.b64encode(data).decode()  # noqa: E731
    conf = {
        "connect": CONNECT_RETRY,
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate_base64": b64(ca_pem),
                    "connect_certificate_base64": b64(cert_pem),
                    "connect_private_key_base64": b64(key_pem),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            },
            "auth": {"usrpwd": {"user": role, "password": password}},
        },
    }
    head = (f"// coaegis {role} credentials for the secure profile (written by `coaegis certs`).\n"
            f"// Secret: it holds the {role}'s password and private key. Use it with --zenoh-config.\n")
    return head + json.dumps(conf, indent=2) + "\n"


EXPECTED = ["ca.crt", "ca.key", "router.crt", "router.key", "passwords.txt",
            *[f"{r}.{ext}" for r in ROLES for ext in ("crt", "key", "json5")]]
# What the router and the services read: a set brought from elsewhere (your own CA) needs only these.
NEEDED = ["ca.crt", "router.crt", "router.key", "passwords.txt", *[f"{r}.json5" for r in ROLES]]


def generate(out: Path, hosts=DEFAULT_HOSTS, days: int = 825) -> dict[str, str]:
    """Write everything into `out`; returns {role: password}."""
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    ca_key, ca_cert = _ca(days)
    ca_pem = _cert_pem(ca_cert)
    _write(out / "ca.crt", ca_pem, secret=False)
    _write(out / "ca.key", _key_pem(ca_key), secret=True)
    router_key = _key()
    _write(out / "router.crt", _cert_pem(_issue(ca_key, ca_cert, "router", router_key, days, list(hosts))), False)
    _write(out / "router.key", _key_pem(router_key), secret=True)
    passwords = {}
    for role in ROLES:
        key = _key()
        cert_pem = _cert_pem(_issue(ca_key, ca_cert, role, key, days))
        key_pem = _key_pem(key)
        _write(out / f"{role}.crt", cert_pem, secret=False)
        _write(out / f"{role}.key", key_pem, secret=True)
        passwords[role] = secrets.token_urlsafe(24)  # [A-Za-z0-9_-]: no ':' to break the dictionary
        _write(out / f"{role}.json5", client_config(role, passwords[role], ca_pem, cert_pem, key_pem).encode(),
               secret=True)
    _write(out / "passwords.txt", "".join(f"{r}:{p}\n" for r, p in passwords.items()).encode(), secret=True)
    return passwords


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis certs", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("dir", type=Path, help="output directory (created, mode 0700)")
    p.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="names or addresses clients use to reach the router (repeatable or comma-separated; "
                        f"always included: {', '.join(DEFAULT_HOSTS)})")
    p.add_argument("--days", type=int, default=825, help="validity of every certificate (default 825)")
    p.add_argument("--force", action="store_true", help="overwrite existing credentials (new passwords)")
    p.add_argument("--if-missing", action="store_true",
                   help="do nothing (exit 0) if DIR already holds what the router and the services read "
                        f"({', '.join(NEEDED[:4])}, ROLE.json5); for container init")
    args = p.parse_args(argv)
    present = [name for name in EXPECTED if (args.dir / name).exists()]
    if present and not args.force:
        if args.if_missing and all((args.dir / name).exists() for name in NEEDED):
            print(f"credentials already in {args.dir}; nothing to do", file=sys.stderr)
            return
        print(f"error: {args.dir} already holds credentials ({', '.join(present[:3])}...); "
              "pass --force to replace them (every role then needs its new config)", file=sys.stderr)
        sys.exit(2)
    if args.days < 1:
        print("error: --days must be >= 1", file=sys.stderr)
        sys.exit(2)
    extra = [h.strip() for item in args.host for h in item.split(",") if h.strip()]
    hosts = list(dict.fromkeys([*DEFAULT_HOSTS, *extra]))
    generate(args.dir, hosts, args.days)
    print(f"wrote a development CA, router and role certificates, passwords and client configs to {args.dir}\n"
          f"  router: --config deploy/zenoh/router.json5 --certs {args.dir}   (names: {', '.join(hosts)})\n"
          + "".join(f"  {r:<9}: --zenoh-config {args.dir / (r + '.json5')}\n" for r in ROLES)
          + "  keep ca.key off the cluster", file=sys.stderr)


if __name__ == "__main__":
    main()
