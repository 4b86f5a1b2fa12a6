"""CURVE security of the stream and control sockets (ZeroMQ's own CURVE and ZAP, via pyzmq).

Policy: a socket bound to a local endpoint (:func:`armcapd.endpoints.is_local`: loopback tcp,
``ipc://``, ``inproc://``) may go without CURVE; any other bind (``tcp://*``, ``0.0.0.0``, an
interface or host name, another IP) needs the server's CURVE keys, and is refused without them.
``[stream] curve = "always"`` puts CURVE on every socket.

A keys directory, as ``armcapd keys generate DIR`` writes it (Z85 certificates, pyzmq's format)::

    DIR/server.key            the server's public key: give it to every client
    DIR/server.key_secret     the server's keypair (mode 0600): stays with the daemon
    DIR/client.key_secret     a client's keypair: give it to that client (with server.key)
    DIR/clients/client.key    the public keys of the clients allowed in (one *.key each)

pyzmq's ``zmq.auth`` (certificates, the ZAP authenticator thread and its asyncio) is imported
when keys are used (:func:`_zmq_auth`), not with this module: a client without CURVE starts
without it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import zmq

from armcapd.endpoints import is_local
from armcapd.errors import ArmcapError

SERVER = "server"
CLIENT = "client"
CLIENTS_DIR = "clients"


class SecurityError(ArmcapError):
    """Missing or unreadable keys, or a non-loopback bind without them; names the endpoint or file."""


def _zmq_auth():
    """pyzmq's ``zmq.auth`` with its ``thread`` (imported on the first use of keys)."""
    import zmq.auth.thread

    return zmq.auth


def _load(path: Path, secret: bool) -> tuple[bytes, bytes | None]:
    if not path.is_file():
        raise SecurityError(f"{path}: missing (`armcapd keys generate {path.parent}` makes the keys)")
    try:
        public, secret_key = _zmq_auth().load_certificate(path)
    except (OSError, ValueError) as e:
        raise SecurityError(f"{path}: not a readable CURVE certificate: {e}") from None
    if secret and not secret_key:
        raise SecurityError(f"{path}: has no secret-key (a public certificate, not a keypair)")
    return public, secret_key


class ClientKeys(NamedTuple):
    """What a CURVE client needs: the server's public key and its own keypair (Z85 bytes).
    (A NamedTuple, not a dataclass: ``dataclasses`` alone is a third of a client's import time.)"""

    server_public: bytes
    public: bytes
    secret: bytes

    @classmethod
    def load(cls, keys_dir) -> "ClientKeys":
        """From ``DIR/server.key`` and ``DIR/client.key_secret`` (as ``keys generate`` writes)."""
        d = Path(keys_dir)
        server_public, _ = _load(d / f"{SERVER}.key", secret=False)
        public, secret = _load(d / f"{CLIENT}.key_secret", secret=True)
        return cls(server_public, public, secret)

    def apply(self, sock: zmq.Socket):
        """Make ``sock`` a CURVE client of the server (before it connects)."""
        sock.curve_serverkey = self.server_public
        sock.curve_publickey = self.public
        sock.curve_secretkey = self.secret


def client_keys(keys) -> ClientKeys | None:
    """``keys``: None (no CURVE), a :class:`ClientKeys`, or a keys directory."""
    if keys is None or isinstance(keys, ClientKeys):
        return keys
    return ClientKeys.load(keys)


class CurveServer:
    """The server's keypair and the ZAP authenticator of one context.

    ``clients_dir``: the directory of allowed clients' public keys (``*.key``), or None to let
    in any client that knows the server's public key (the traffic is still encrypted). The
    authenticator thread runs while at least one socket uses the keys (``apply`` ...
    ``release``).
    """

    def __init__(self, public: bytes, secret: bytes, clients_dir: Path | None, always: bool = False,
                 context=None):
        self.public, self.secret, self.clients_dir, self.always = public, secret, clients_dir, always
        self.context = context or zmq.Context.instance()
        self._auth = None   # the zmq.auth.thread.ThreadAuthenticator while a socket uses the keys
        self._users = 0

    def apply(self, sock: zmq.Socket):
        """Make ``sock`` a CURVE server (before it binds); starts the authenticator if needed."""
        if self._auth is None:
            zauth = _zmq_auth()
            auth = zauth.thread.ThreadAuthenticator(self.context)
            auth.start()
            auth.configure_curve(domain="*", location=str(self.clients_dir) if self.clients_dir
                                 else zauth.CURVE_ALLOW_ANY)
            self._auth = auth
        self._users += 1
        sock.curve_secretkey = self.secret
        sock.curve_publickey = self.public
        sock.curve_server = True

    def release(self):
        """One socket that used the keys is closed; the last one stops the authenticator."""
        self._users -= 1
        if self._users <= 0 and self._auth is not None:
            self._auth.stop()
            self._auth = None
            self._users = 0


def secure(sock: zmq.Socket, endpoint: str, curve: CurveServer | None, what: str) -> CurveServer | None:
    """Before ``sock`` binds ``endpoint``: make it a CURVE server if ``curve`` covers the endpoint
    (returns ``curve``: the socket's owner calls its ``release`` on close), else None; refuses
    a non-local endpoint without CURVE (raises SecurityError; ``what`` names the socket)."""
    if curve is not None and (curve.always or not is_local(endpoint)):
        curve.apply(sock)
        return curve
    if not is_local(endpoint):
        raise SecurityError(f"the {what} socket's {endpoint} is not a loopback address: binding it "
                            f"needs CURVE keys (set [stream] keys_dir to a directory made by "
                            f"`armcapd keys generate DIR`)")
    return None


def _resolve(path: str, base: Path) -> Path:
    p = Path(os.path.expanduser(path))
    return p if p.is_absolute() else base / p


def server_curve(stream: dict, config_path=None, context=None) -> CurveServer | None:
    """The :class:`CurveServer` the ``[stream]`` section asks for, or None when every socket
    is local and ``curve = "auto"``. Relative directories are taken from the config file's
    directory (the current one without a file). Raises SecurityError naming the endpoint and
    the missing key file when keys are needed and not there."""
    names = {"pub": "stream", "ctl": "control"}
    needs = [k for k in names if stream["curve"] == "always" or not is_local(stream[k])]
    if not needs:
        return None
    why = ", ".join(f"stream.{k} = {stream[k]}" for k in needs)
    why += " (curve = \"always\")" if stream["curve"] == "always" else " (not loopback)"
    if not stream["keys_dir"]:
        raise SecurityError(f"{why} needs CURVE keys, and stream.keys_dir is not set: make them "
                            f"with `armcapd keys generate DIR` and set keys_dir = \"DIR\"")
    cfg = Path(config_path) if config_path else None
    base = cfg.parent if cfg is not None and cfg.is_file() else Path.cwd()
    keys_dir = _resolve(stream["keys_dir"], base)
    secret_file = keys_dir / f"{SERVER}.key_secret"
    if not secret_file.is_file():
        raise SecurityError(f"{why} needs CURVE keys, and {secret_file} is missing "
                            f"(`armcapd keys generate {keys_dir}` makes them)")
    public, secret = _load(secret_file, secret=True)
    clients = None
    if stream["require_client_keys"]:
        clients = _resolve(stream["clients_dir"], base) if stream["clients_dir"] else keys_dir / CLIENTS_DIR
        if not clients.is_dir() or not any(clients.glob("*.key")):
            raise SecurityError(f"{why}: stream.require_client_keys is on, and {clients} holds no "
                                f"client public key (*.key; `armcapd keys generate` puts one there)")
    return CurveServer(public, secret, clients, always=stream["curve"] == "always", context=context)


def generate(keys_dir, force: bool = False) -> dict[str, Path]:
    """Write a server and a client keypair into ``keys_dir`` (made 0700 if new; secrets 0600)
    and allow the client (its public key in ``clients/``). Refuses to overwrite keys unless
    ``force``. Returns the files written, by role."""
    d = Path(keys_dir)
    clients = d / CLIENTS_DIR
    files = {f"{SERVER}_public": d / f"{SERVER}.key", f"{SERVER}_secret": d / f"{SERVER}.key_secret",
             f"{CLIENT}_public": d / f"{CLIENT}.key", f"{CLIENT}_secret": d / f"{CLIENT}.key_secret",
             "allowed": clients / f"{CLIENT}.key"}
    there = [str(p) for p in files.values() if p.exists()]
    if there and not force:
        raise SecurityError(f"{', '.join(there)}: already there (--force replaces the keys)")
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        clients.mkdir(mode=0o755, exist_ok=True)
        old = os.umask(0o077)        # the secret files are never readable by others, not even briefly
        try:
            for name in (SERVER, CLIENT):
                _zmq_auth().create_certificates(d, name)
        finally:
            os.umask(old)
        for name in (SERVER, CLIENT):
            (d / f"{name}.key").chmod(0o644)
        files["allowed"].write_bytes(files[f"{CLIENT}_public"].read_bytes())
    except OSError as e:
        raise SecurityError(f"{keys_dir}: cannot write the keys: {e}") from None
    return files
