"""CURVE authentication for the ZeroMQ links, and the loopback rule for network endpoints.

Every endpoint binds loopback unless told otherwise. A ZeroMQ link that leaves the machine
(the fake robot on a lab network) must use CURVE: the server proves who it is with its secret
key, and it accepts only clients whose public key sits in its `authorized_clients/` folder. A
peer without an authorised key cannot complete the handshake, so it can neither send a command
nor inject a perception event nor read any event: the server never sees its messages.

`nao-session keys generate DIR` writes (see the README it puts in DIR):

    server.key             server public key      both machines
    server.key_secret      server secret key      robot side only
    client.key             client public key      (copy kept for reference)
    client.key_secret      client secret key      runtime side only
    authorized_clients/    client public keys     robot side: who may connect

`CurveKeys.load(DIR)` reads whatever of these DIR holds; `apply_server` needs the server's
secret and at least one authorised client, `apply_client` the client's secret and the server's
public key. Missing or malformed files are `UserError`s naming the file.
"""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.core.errors import UserError
from runtime.core.paths import is_file, is_folder

SERVER = "server"
CLIENT = "client"
AUTHORIZED_DIR = "authorized_clients"
README_NAME = "README.txt"

README_TEXT = """\
CURVE keys for nao-session's ZeroMQ links (made by `nao-session keys generate`).

Which file goes where
---------------------
On the ROBOT side (the machine running `nao-session fake-robot --curve-keys DIR`):
    server.key_secret      the server's secret key           KEEP PRIVATE
    server.key             the server's public key
    authorized_clients/    public keys of the clients allowed to connect (client.key)

On the RUNTIME side (the machine running `nao-session run ... --curve-keys DIR`,
or a scenario with [security] curve_keys = "DIR"):
    client.key_secret      the client's secret key           KEEP PRIVATE
    server.key             the server's public key (so the client knows whom it talks to)

client.key is the client's public key; it is already copied into authorized_clients/.
To let another runtime machine connect, generate keys for it and copy its client.key
(renamed, e.g. laptop2.key) into the robot side's authorized_clients/ folder.

A peer whose public key is not in authorized_clients/ cannot complete the handshake:
it cannot command the robot, inject perception events or read any event.
Never copy a *.key_secret file to a machine that does not need it.
"""


@dataclass
class CurveKeys:
    """The CURVE keys found in one directory, and the authenticators started with them."""

    directory: Path
    server_public: bytes | None = None
    server_secret: bytes | None = None
    client_public: bytes | None = None
    client_secret: bytes | None = None
    authorized: dict[bytes, Path] = field(default_factory=dict)
    _authenticators: list[Any] = field(default_factory=list, repr=False)

    @classmethod
    def load(
        cls, directory: str | Path, *, file: str | Path | None = None, where: str | None = "--curve-keys"
    ) -> CurveKeys:
        """Read the keys in `directory` (`file`/`where` name where the directory was given)."""
        root = Path(directory)
        if is_file(root):
            raise UserError(
                f"{root} is a file: give the CURVE key directory that `nao-session keys generate` made",
                file=file,
                where=where,
            )
        if not is_folder(root):
            raise UserError(f"CURVE key directory not found: {root}", file=file, where=where)
        keys = cls(directory=root)
        keys.server_public, keys.server_secret = _read_pair(root, SERVER)
        keys.client_public, keys.client_secret = _read_pair(root, CLIENT)
        keys.authorized = _read_authorized(root / AUTHORIZED_DIR)
        if keys.server_public is None and keys.client_secret is None and not keys.authorized:
            raise UserError(
                f"no CURVE keys in {root} (make some with `nao-session keys generate DIR`)", file=file, where=where
            )
        return keys

    # --- the two ends of a link ----------------------------------------------------------------
    def apply_server(self, sock: Any, ctx: Any) -> None:
        """Make `sock` a CURVE server that accepts only the authorised client keys.

        Starts a ZAP authenticator on `ctx` (one per context); call `close()` before
        terminating the context.
        """
        from zmq.auth.asyncio import AsyncioAuthenticator

        if self.server_secret is None or self.server_public is None:
            raise UserError(f"the serving side needs {SERVER}.key_secret in {self.directory}", where="--curve-keys")
        if not self.authorized:
            raise UserError(
                f"no authorised client keys in {self.directory / AUTHORIZED_DIR} (copy the runtime's client.key there)",
                where="--curve-keys",
            )
        if not any(getattr(a, "context", None) is ctx for a in self._authenticators):
            auth = AsyncioAuthenticator(ctx)
            auth.start()
            auth.configure_curve(domain="*", location=str(self.directory / AUTHORIZED_DIR))
            self._authenticators.append(auth)
        sock.curve_secretkey = self.server_secret
        sock.curve_publickey = self.server_public
        sock.curve_server = True

    def apply_client(self, sock: Any) -> None:
        """Make `sock` a CURVE client that talks only to the server whose public key we hold."""
        if self.client_secret is None or self.client_public is None:
            raise UserError(f"the connecting side needs {CLIENT}.key_secret in {self.directory}", where="--curve-keys")
        if self.server_public is None:
            raise UserError(
                f"the connecting side needs the server's public key {SERVER}.key in {self.directory}",
                where="--curve-keys",
            )
        sock.curve_secretkey = self.client_secret
        sock.curve_publickey = self.client_public
        sock.curve_serverkey = self.server_public

    def close(self) -> None:
        """Stop the authenticators this object started (before `ctx.term()`)."""
        for auth in self._authenticators:
            auth.stop()
        self._authenticators.clear()


def _read_key(path: Path) -> tuple[bytes, bytes | None]:
    import zmq.auth

    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError, IndexError) as exc:
        raise UserError(f"not a readable CURVE key file ({exc})", file=path) from None
    if len(public) != 40 or (secret is not None and len(secret) != 40):
        raise UserError("malformed CURVE key (expected 40 Z85 characters)", file=path)
    return public, secret


def _read_pair(root: Path, name: str) -> tuple[bytes | None, bytes | None]:
    """(public, secret) of `name`; the secret file also holds the public key."""
    secret_file, public_file = root / f"{name}.key_secret", root / f"{name}.key"
    if secret_file.is_file():
        return _read_key(secret_file)
    if public_file.is_file():
        return _read_key(public_file)[0], None
    return None, None


def _read_authorized(folder: Path) -> dict[bytes, Path]:
    if not folder.is_dir():
        return {}
    return {_read_key(path)[0]: path for path in sorted(folder.glob("*.key"))}


def generate(directory: Path, *, force: bool = False) -> list[Path]:
    """Create server and client key pairs in `directory` (see the module docstring)."""
    import zmq.auth

    existing = [p for p in (directory / f"{SERVER}.key_secret", directory / f"{CLIENT}.key_secret") if p.exists()]
    if existing and not force:
        raise UserError("keys already exist here (use --force to replace them)", file=existing[0])
    try:
        (directory / AUTHORIZED_DIR).mkdir(parents=True, exist_ok=True)
        os.chmod(directory, 0o700)
        written: list[Path] = []
        for name in (SERVER, CLIENT):
            public, secret = (Path(p) for p in zmq.auth.create_certificates(directory, name))
            os.chmod(secret, 0o600)
            written += [public, secret]
        authorized = directory / AUTHORIZED_DIR / f"{CLIENT}.key"
        authorized.write_bytes((directory / f"{CLIENT}.key").read_bytes())
        readme = directory / README_NAME
        readme.write_text(README_TEXT, encoding="utf-8")
    except OSError as exc:
        raise UserError(f"cannot write keys: {exc.strerror or exc}", file=directory) from None
    return [*written, authorized, readme]


# --- the loopback rule --------------------------------------------------------------------------


def endpoint_host(address: str) -> str:
    """The host part of a ZeroMQ address ('' for ipc:// and inproc://)."""
    scheme, sep, rest = address.partition("://")
    if not sep or scheme not in ("tcp", "ws", "wss", "udp", "http", "https"):
        return ""
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    host = host.split(";")[-1]  # tcp://source;dest
    return host.strip("[]")


def host_is_loopback(host: str) -> bool:
    """A host (name or address) that never leaves this machine; '*', an interface name or another
    host name is reachable from the network."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def address_is_loopback(address: str) -> bool:
    """A ZeroMQ address that never leaves this machine (loopback tcp://, ipc://, inproc://)."""
    host = endpoint_host(address)
    return host == "" or host_is_loopback(host)


def require_curve_off_loopback(address: str, keys: CurveKeys | None, *, where: str) -> None:
    """A ZeroMQ link that can leave this machine must be authenticated."""
    if keys is None and not address_is_loopback(address):
        raise UserError(
            f"{address} is reachable from the network: ZeroMQ links off loopback need CURVE "
            f"keys (--curve-keys DIR; make them with `nao-session keys generate DIR`)",
            where=where,
        )
