"""The Python client of the daemon's pose stream (see :mod:`armcapd.stream.client`)."""

from armcapd.stream.client import DEFAULT_PUB, Subscriber, subscribe

__all__ = ["DEFAULT_PUB", "Subscriber", "subscribe"]
