"""HTTPS for a rig shared beyond loopback: the certificate's check and fingerprint.

``serve --tls-cert F --tls-key F`` hands both to uvicorn (the main port) and to the e-stop
port. A lab gets a certificate from its own CA (the browsers of the lab trust it), or makes a
self-signed one (``openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days
825 -subj /CN=rig1 -addext subjectAltName=DNS:rig1,IP:10.0.0.5 -keyout rig.key -out rig.crt``)
whose SHA-256 fingerprint ``serve`` prints and the page shows, so a user can compare it with
what the browser's certificate dialog says before trusting it.
"""

from __future__ import annotations

import hashlib
import ssl
from pathlib import Path

from server.settings import Settings

__all__ = ["check_tls", "fingerprint_sha256", "insecure_warning", "server_context"]


class TlsError(ValueError):
    """The certificate or key cannot be used (the message names the file and why)."""


def fingerprint_sha256(cert: Path) -> str:
    """The certificate's SHA-256 fingerprint, ``AB:CD:...`` (what browsers show)."""
    der = ssl.PEM_cert_to_DER_cert(cert.read_text(encoding="ascii", errors="replace"))
    digest = hashlib.sha256(der).hexdigest().upper()
    return ":".join(digest[i : i + 2] for i in range(0, len(digest), 2))


def server_context(settings: Settings) -> ssl.SSLContext | None:
    """A server-side TLS context from the settings' certificate and key (None without TLS)."""
    if not settings.tls:
        return None
    assert settings.tls_cert is not None and settings.tls_key is not None
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(str(settings.tls_cert), str(settings.tls_key))
    return ctx


def check_tls(settings: Settings) -> str | None:
    """Check the certificate and key load together; their fingerprint, or None without TLS.

    Raises
    ------
    server.cli.serve.ArgError
        Naming ``--tls-cert`` / ``--tls-key`` and why (missing, not PEM, key does not match).
    """
    from pam_control.cli import ArgError

    if not settings.tls:
        return None
    assert settings.tls_cert is not None and settings.tls_key is not None
    for flag, path in (("--tls-cert", settings.tls_cert), ("--tls-key", settings.tls_key)):
        if not path.is_file():
            raise ArgError(f"{flag} {path}: not a readable file")
    try:
        server_context(settings)
        return fingerprint_sha256(settings.tls_cert)
    except (ssl.SSLError, ValueError, OSError) as exc:
        raise ArgError(
            f"--tls-cert {settings.tls_cert} / --tls-key {settings.tls_key}: cannot be used "
            f"together ({exc})"
        ) from None


def insecure_warning(settings: Settings) -> str | None:
    """The one-line warning for a token sent in clear text beyond loopback, or None."""
    if settings.tls or settings.loopback or not settings.token:
        return None
    return (
        f"serving {settings.host} with a token but without TLS: every request carries the "
        "token in clear text on the network; give --tls-cert and --tls-key (docs/server.md)"
    )
