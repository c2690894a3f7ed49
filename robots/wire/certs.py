"""X.509 for the fleet's bus: one private certificate authority and the certificates it
issues, as PEM bytes (``voa security init`` writes them; ``robots/wire/security.py`` says
which process uses which).

Keys are ECDSA P-256 (what rustls, under Zenoh's TLS link, verifies fastest among the kinds
it takes), private keys PKCS#8 PEM without a passphrase (Zenoh reads them from files and
asks for none: the file's permissions protect them).  A leaf certificate names its holder
in its common name — the name Zenoh's access control matches (``cert_common_names``) — and,
for a server, the host names and addresses clients connect to in its subject alternative
names; rustls checks those against the endpoint a client dials.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

#: What ``voa security init`` gives a certificate by default, days.
DEFAULT_DAYS = 825
#: Issued certificates start this long before "now", so a peer whose clock is a little
#: behind does not refuse a certificate made a moment ago.
BACKDATE = dt.timedelta(minutes=5)


@dataclass(frozen=True)
class Issued:
    """A certificate and its private key, both PEM."""

    cert_pem: bytes
    key_pem: bytes


@dataclass(frozen=True)
class Authority:
    """The certificate authority: its certificate and key, to issue leaves with."""

    cert: x509.Certificate
    key: ec.EllipticCurvePrivateKey

    @property
    def issued(self) -> Issued:
        return Issued(_cert_pem(self.cert), _key_pem(self.key))

    @classmethod
    def load(cls, cert_pem: bytes, key_pem: bytes) -> Authority:
        key = serialization.load_pem_private_key(key_pem, password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ValueError("the CA key is not an EC key")
        return cls(x509.load_pem_x509_certificate(cert_pem), key)


def new_authority(name: str, days: int = DEFAULT_DAYS, now: dt.datetime | None = None) -> Authority:
    """A self-signed CA named ``name`` that may only sign leaf certificates (path length 0)."""
    key = ec.generate_private_key(ec.SECP256R1())
    start = (now or dt.datetime.now(dt.UTC)) - BACKDATE
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return Authority(cert, key)


def issue(
    ca: Authority,
    common_name: str,
    *,
    hosts: Sequence[str] = (),
    server: bool = False,
    days: int = DEFAULT_DAYS,
    now: dt.datetime | None = None,
) -> Issued:
    """A leaf certificate for ``common_name`` signed by ``ca``.

    ``hosts`` (DNS names or IP addresses) go into the subject alternative names; without any,
    the common name itself does (rustls wants a SAN on every certificate it parses).  A
    ``server`` certificate may authenticate both ends of a link (a router also dials other
    routers); others only the client end."""
    key = ec.generate_private_key(ec.SECP256R1())
    start = (now or dt.datetime.now(dt.UTC)) - BACKDATE
    names = [_san(h) for h in (hosts or [common_name])]
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if server:
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    ca_ski = ca.cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca.cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(min(start + dt.timedelta(days=days), ca.cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(ca.key, hashes.SHA256())
    )
    return Issued(_cert_pem(cert), _key_pem(key))


def common_name(cert_pem: bytes) -> str:
    """The common name in a PEM certificate's subject."""
    cert = x509.load_pem_x509_certificate(cert_pem)
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def alternative_names(cert_pem: bytes) -> list[str]:
    """A PEM certificate's subject alternative names, DNS names and addresses as text."""
    cert = x509.load_pem_x509_certificate(cert_pem)
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return [str(n.value) for n in san]


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
