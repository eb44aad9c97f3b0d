"""Joining a Ray cluster safely: warn when the cluster is reached over the network without authentication
(:func:`warn_if_unauthenticated`: Ray's ``RAY_AUTH_MODE=token`` off or missing, loopback never warns), and pick
the credential variables that the sweep passes on to trials on other nodes through the job's ``runtime_env``
(:func:`variables_set`: MLflow's and an object store's, which trials there do not inherit). See docs/sweeps.md,
"On a cluster: tracking server and security".
"""

from __future__ import annotations

import ipaddress
import os
import sys
from collections.abc import Mapping, Sequence
from typing import TextIO

#: The MLflow client's credential and TLS variables a trial needs to reach an authenticated tracking server.
TRACKING_CREDENTIAL_VARS = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_TOKEN",
                            "MLFLOW_TRACKING_SERVER_CERT_PATH", "MLFLOW_TRACKING_CLIENT_CERT_PATH")
DOCS = "docs/sweeps.md, 'On a cluster: tracking server and security'"


def address_host(address: str) -> str | None:
    """The host of a Ray address (``10.0.0.5:6379``, ``ray://head:10001``, ``[::1]:6379``, ``::1``), or None
    for ``auto`` / ``local`` / an empty address (no host named)."""
    text = address.strip().split("://", 1)[-1].split("/", 1)[0]
    if not text or text.lower() in ("auto", "local"):
        return None
    if text.startswith("["):  # [v6]:port
        return text[1:].split("]", 1)[0]
    if text.count(":") == 1:  # host:port
        return text.split(":", 1)[0]
    return text  # a bare host, or a bare IPv6 address


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback IP literals (127.0.0.0/8, ::1, ::ffff:127.x)."""
    if host.lower().rstrip(".") == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False  # a host name: it may be any machine
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return ip.ipv4_mapped.is_loopback
    return ip.is_loopback


def ray_auth_mode() -> str | None:
    """``"token"`` or ``"disabled"``: Ray's authentication mode in this process (``RAY_AUTH_MODE``, read once by
    Ray), or None when this Ray version has no token authentication."""
    try:
        from ray._private.authentication.authentication_utils import is_token_auth_enabled
    except ImportError:
        return None
    return "token" if is_token_auth_enabled() else "disabled"


def unauthenticated_join_warning(address: str, auth_mode: str | None) -> str | None:
    """The warning for joining ``address`` with ``auth_mode`` (see :func:`ray_auth_mode`), or None if safe."""
    host = address_host(address)
    if host is None or is_loopback_host(host) or auth_mode == "token":
        return None
    if auth_mode is None:
        cause = "this Ray version has no token authentication"
        fix = "use a Ray with token authentication (RAY_AUTH_MODE=token) or keep the cluster on a private network"
    else:
        cause = "Ray's token authentication is disabled (RAY_AUTH_MODE=disabled)"
        fix = ("start every node and this driver with RAY_AUTH_MODE=token and the cluster's token "
               "(ray get-auth-token on the head node, in ~/.ray/auth_token)")
    return (f"warning: joining the Ray cluster at {address} without authentication: {cause}, so anyone who can "
            f"reach its ports can run code on it; {fix} ({DOCS})")


def warn_if_unauthenticated(address: str, stream: TextIO | None = None) -> str | None:
    """Print :func:`unauthenticated_join_warning` for ``address`` (one line on stderr); returns it."""
    if message := unauthenticated_join_warning(address, ray_auth_mode()):
        print(message, file=stream or sys.stderr, flush=True)
    return message


def variables_set(names: Sequence[str], environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The variables of ``names`` set (not empty) in ``environ`` (default: ours), in the order of ``names``."""
    source = os.environ if environ is None else environ
    return {key: source[key] for key in names if source.get(key)}
