"""ZeroMQ endpoints as the config and the command line give them: checked, and told local or not.

Pure (no zmq import): ``config check`` and the CURVE policy (:mod:`armcapd.stream.security`)
read the same rules. Local means only this machine can reach it: ``ipc://``, ``inproc://``, and
``tcp://`` on a loopback address (``127.0.0.0/8``, ``::1``, ``::ffff:127.x.x.x``) or the names
``localhost`` and ``lo``.
"""

from __future__ import annotations

import ipaddress

DEFAULT_PUB = "tcp://127.0.0.1:5555"   # the pose stream (the daemon's XPUB binds it)
DEFAULT_CTL = "tcp://127.0.0.1:5556"   # control (the daemon's ROUTER binds it)

TRANSPORTS = ("tcp://", "ipc://", "inproc://")
LOCAL_HOSTS = {"localhost", "lo"}   # ZeroMQ also binds to an interface by its name
LOCAL_TRANSPORTS = ("ipc://", "inproc://")


def _host_port(endpoint: str) -> tuple[str, str]:
    """(host, port) of a ``tcp://HOST:PORT`` endpoint, host without its IPv6 brackets."""
    rest = endpoint[len("tcp://"):]
    host, _, port = rest.rpartition(":")
    return host.strip("[]"), port


def _loopback_ip(host: str) -> bool:
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


def is_local(endpoint: str) -> bool:
    """True for an endpoint only this machine can reach (see the module docstring)."""
    if endpoint.startswith(LOCAL_TRANSPORTS):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host, _ = _host_port(endpoint)
    return host in LOCAL_HOSTS or _loopback_ip(host)


def problem(endpoint: str, bind: bool = True) -> str | None:
    """What is wrong with ``endpoint`` (None: nothing): a transport ZeroMQ does not have here, a
    tcp endpoint without a host or with a port outside 1..65535 (``*`` binds any free port)."""
    if not endpoint.startswith(TRANSPORTS):
        return f"{endpoint!r} is not of the form tcp://HOST:PORT, ipc://PATH or inproc://NAME"
    if endpoint.startswith(LOCAL_TRANSPORTS):
        return None if endpoint.split("://", 1)[1] else f"{endpoint!r} names no path"
    host, port = _host_port(endpoint)
    if not host or not port:
        return f"{endpoint!r} is not of the form tcp://HOST:PORT"
    if port == "*" and bind:
        return None
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        return f"{endpoint!r}: the port must be a number in 1..65535, got {port!r}"
    return None
