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
import sys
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
    """Create server and client key pairs in `directory` (see the module docstring).

    Every file is created exclusively and without following a symbolic link (a `server.key`
    planted as a link to another file makes this refuse, never write through it); `--force`
    removes the old entries first (a link itself, not its target). Folders this creates are
    0700; a folder that already existed keeps its mode (it is the user's), with a warning when
    other users may write into it. Secret files are 0600.
    """
    import zmq

    authorized = directory / AUTHORIZED_DIR
    server_public, server_secret = zmq.curve_keypair()
    client_public, client_secret = zmq.curve_keypair()
    files = [
        (directory / f"{SERVER}.key", _certificate(server_public), 0o644),
        (directory / f"{SERVER}.key_secret", _certificate(server_public, server_secret), 0o600),
        (directory / f"{CLIENT}.key", _certificate(client_public), 0o644),
        (directory / f"{CLIENT}.key_secret", _certificate(client_public, client_secret), 0o600),
        (authorized / f"{CLIENT}.key", _certificate(client_public), 0o644),
        (directory / README_NAME, README_TEXT, 0o644),
    ]
    existing = [path for path, _, _ in files if os.path.lexists(path)]
    if existing and not force:
        raise UserError("keys already exist here (use --force to replace them)", file=existing[0])
    try:
        _private_folder(directory)
        _private_folder(authorized)
        for path in existing:
            path.unlink()  # a symbolic link is removed, its target untouched
        for path, text, mode in files:
            _create_exclusively(path, text, mode)
    except FileExistsError as exc:
        raise UserError("appeared while writing the keys (something else writes here)", file=exc.filename) from None
    except OSError as exc:
        raise UserError(f"cannot write keys: {exc.strerror or exc}", file=exc.filename or directory) from None
    return [path for path, _, _ in files]


def _certificate(public: bytes, secret: bytes | None = None) -> str:
    """A ZeroMQ certificate file (the format `zmq.auth.load_certificate` reads)."""
    kind = "Secret" if secret is not None else "Public"
    lines = [
        f"#   ZeroMQ CURVE {kind} Certificate (made by `nao-session keys generate`)",
        "#   KEEP PRIVATE: never copy this file to a machine that does not need it" if secret else "#",
        "",
        "metadata",
        "curve",
        f'    public-key = "{public.decode()}"',
        *([f'    secret-key = "{secret.decode()}"'] if secret is not None else []),
    ]
    return "\n".join(lines) + "\n"


def _private_folder(folder: Path) -> None:
    """Create `folder` (and missing parents) 0700; leave an existing one's mode alone, but refuse a
    symbolic link and warn when others may write into it."""
    if folder.is_symlink():
        raise UserError("is a symbolic link: give the key folder itself", file=folder)
    if folder.exists() and not folder.is_dir():
        raise UserError("is a file, not a folder for keys", file=folder)
    if folder.is_dir():
        if folder.stat().st_mode & 0o022:
            print(
                f"nao-session: warning: {folder} can be written by other users: they could replace the public keys",
                file=sys.stderr,
            )
        return
    missing = [folder, *(p for p in folder.parents if not p.exists())]
    for path in reversed(missing):
        path.mkdir(mode=0o700)
        os.chmod(path, 0o700)  # a folder we just made (mkdir's mode is cut by the umask)


def _create_exclusively(path: Path, text: str, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
    with os.fdopen(fd, "w", encoding="utf-8") as out:
        out.write(text)
    os.chmod(path, mode)  # our own new file (os.open's mode is cut by the umask)


# --- the loopback rule --------------------------------------------------------------------------


LOCAL_SCHEMES = ("ipc", "inproc")  # never leave this machine: no keys needed


def endpoint_host(address: str) -> str:
    """The host part of a tcp:// ZeroMQ address (its destination for `tcp://source;dest:port`);
    '' for any other scheme."""
    scheme, sep, rest = address.partition("://")
    if not sep or scheme != "tcp":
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
    """A ZeroMQ address that never leaves this machine: ipc://, inproc:// or tcp:// to a loopback
    host. An allow-list: every other transport (tipc://, udp://, pgm://, ws://, vmci://, a scheme
    ZeroMQ adds later) counts as reachable from the network and needs CURVE keys."""
    scheme, sep, _ = address.partition("://")
    if not sep:
        return False
    if scheme in LOCAL_SCHEMES:
        return True
    return scheme == "tcp" and host_is_loopback(endpoint_host(address))


def require_curve_off_loopback(address: str, keys: CurveKeys | None, *, where: str) -> None:
    """A ZeroMQ link that can leave this machine must be authenticated."""
    if keys is None and not address_is_loopback(address):
        raise UserError(
            f"{address} is reachable from the network: ZeroMQ links off loopback need CURVE "
            f"keys (--curve-keys DIR; make them with `nao-session keys generate DIR`)",
            where=where,
        )
