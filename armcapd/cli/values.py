"""Checks of a command's numbers and endpoints, made before the work: a bad one is an
:class:`~armcapd.errors.ArmcapError` naming the flag (one line, exit 2)."""

from __future__ import annotations

import math
import re

from armcapd.errors import ArmcapError

#: ZeroMQ transports a user may name: tcp://HOST:PORT, ipc://PATH
_ENDPOINT = re.compile(r"^(tcp://(?P<host>\[[^\]]+\]|[^:/\[\]]+):(?P<port>\d+|\*)|ipc://.+)$")


def endpoint(text, flag="--endpoint"):
    """``text`` if it is tcp://HOST:PORT (port 1-65535) or ipc://PATH, else an error."""
    m = _ENDPOINT.match(text or "")
    if not m:
        raise ArmcapError(f"{flag} {text!r}: expected tcp://HOST:PORT or ipc://PATH")
    port = m.group("port")
    if port and port != "*" and not 1 <= int(port) <= 65535:
        raise ArmcapError(f"{flag} {text!r}: port must be 1-65535")
    return text


def finite(value, flag, low=None, low_open=False):
    """``value`` if finite and at least ``low`` (above it with ``low_open``), else an error."""
    if value is None:
        return value
    if not math.isfinite(value):
        raise ArmcapError(f"{flag}: expected a finite number, got {value}")
    if low is not None and (value <= low if low_open else value < low):
        raise ArmcapError(f"{flag}: must be {'above' if low_open else 'at least'} {low:g}, got {value:g}")
    return value
