"""Where the MQTT broker is and how to log in to it, shared by the companion, the shim and
``fleet`` (pure, except ``BrokerSpec.ssl_context``, which reads the certificate files).

A broker is ``mqtt://HOST[:PORT]`` (plain TCP, default port 1883) or ``mqtts://HOST[:PORT]``
(TLS, default 8883); ``tcp://`` and a bare ``HOST:PORT`` mean ``mqtt://``. A URL may name the
user (``mqtts://vehicle3@broker``) but never carries a password: a password on a command line
is visible to every user of the machine (``ps``), so it comes from a credentials file or the
environment.

Credentials (``MqttAuth``), first found wins:

1. ``--mqtt-credentials FILE`` (or env ``FORMATION_MQTT_CREDENTIALS=FILE``): a YAML file
   ``{username: vehicle3, password: "..."}``; it should be readable by its owner only;
2. env ``FORMATION_MQTT_USERNAME`` and ``FORMATION_MQTT_PASSWORD``;
3. the URL's user name, without a password.

TLS: ``--mqtt-ca FILE`` (env ``FORMATION_MQTT_CA``) is the CA that signed the broker's
certificate (default: the system's CAs); ``--mqtt-cert`` / ``--mqtt-key`` (env
``FORMATION_MQTT_CERT`` / ``FORMATION_MQTT_KEY``) an optional client certificate. The broker's
certificate must name the host of the URL (checked).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import ssl
import stat
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import yaml

from formation.errors import ConfigError

ENV_CREDENTIALS = "FORMATION_MQTT_CREDENTIALS"
ENV_USERNAME = "FORMATION_MQTT_USERNAME"
ENV_PASSWORD = "FORMATION_MQTT_PASSWORD"
ENV_CA = "FORMATION_MQTT_CA"
ENV_CERT = "FORMATION_MQTT_CERT"
ENV_KEY = "FORMATION_MQTT_KEY"

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}


@dataclass(frozen=True)
class MqttAuth:
    """Who we are to the broker. ``source`` says where the credentials came from (for logs;
    never the password)."""

    username: str | None = None
    password: str | None = field(default=None, repr=False)
    source: str = ""


@dataclass(frozen=True)
class BrokerSpec:
    """An MQTT broker and how to reach it."""

    host: str
    port: int
    tls: bool = False
    auth: MqttAuth = field(default_factory=MqttAuth)
    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None

    @property
    def url(self) -> str:
        """The URL without credentials (what logs and children's ``--broker`` get)."""
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    def describe(self) -> str:
        who = f" as {self.auth.username!r}" if self.auth.username else ""
        return f"{self.url}{who}"

    def with_auth(self, auth: MqttAuth) -> BrokerSpec:
        return replace(self, auth=auth)

    def ssl_context(self) -> ssl.SSLContext | None:
        """The TLS context of an ``mqtts://`` broker (None for plain ``mqtt://``); a missing or
        unreadable certificate file is a ``ConfigError`` naming its option."""
        if not self.tls:
            return None
        try:
            ctx = ssl.create_default_context(
                cafile=str(self.ca_file) if self.ca_file is not None else None
            )
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError("--mqtt-ca", f"cannot load {self.ca_file}: {exc}") from None
        if self.cert_file is not None:
            try:
                ctx.load_cert_chain(
                    str(self.cert_file), str(self.key_file) if self.key_file else None
                )
            except (OSError, ssl.SSLError) as exc:
                raise ConfigError(
                    "--mqtt-cert", f"cannot load {self.cert_file} / {self.key_file}: {exc}"
                ) from None
        return ctx

    def client_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``aiomqtt.Client`` (host and port included)."""
        kw: dict[str, Any] = {"hostname": self.host, "port": self.port}
        if self.auth.username is not None:
            kw["username"] = self.auth.username
            kw["password"] = self.auth.password
        ctx = self.ssl_context()
        if ctx is not None:
            kw["tls_context"] = ctx
        return kw


def parse_broker_url(url: str, option: str = "--broker") -> BrokerSpec:
    """``mqtt://``, ``mqtts://``, ``tcp://`` or bare ``host:port`` → BrokerSpec (no secrets)."""
    text = url.strip()
    if "://" not in text:
        text = "mqtt://" + text
    parts = urlsplit(text)
    scheme = "mqtt" if parts.scheme == "tcp" else parts.scheme
    if scheme not in DEFAULT_PORTS:
        raise ConfigError(option, f"expected mqtt://HOST:PORT or mqtts://HOST:PORT, got {url!r}")
    if parts.password is not None:
        raise ConfigError(
            option,
            "a password in the broker URL would be visible to every user (ps); put it in a "
            "credentials file (--mqtt-credentials FILE) or FORMATION_MQTT_PASSWORD",
        )
    if not parts.hostname:
        raise ConfigError(option, f"missing host in {url!r}")
    try:
        port = parts.port or DEFAULT_PORTS[scheme]
    except ValueError:
        raise ConfigError(option, f"bad port in {url!r}") from None
    auth = MqttAuth(unquote(parts.username), None, "URL") if parts.username else MqttAuth()
    return BrokerSpec(parts.hostname, port, tls=scheme == "mqtts", auth=auth)


def read_credentials(path: Path, option: str = "--mqtt-credentials") -> MqttAuth:
    """A credentials file: YAML ``{username: ..., password: ...}``."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(option, f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        doc = None
    if not isinstance(doc, dict) or not isinstance(doc.get("username"), str):
        raise ConfigError(option, f"{path}: expected YAML 'username: NAME' and 'password: ...'")
    pw = doc.get("password")
    if pw is not None and not isinstance(pw, str | int):
        raise ConfigError(option, f"{path}: 'password' must be a string")
    unknown = sorted(set(doc) - {"username", "password"})
    if unknown:
        raise ConfigError(option, f"{path}: unknown keys {unknown} (only username, password)")
    return MqttAuth(doc["username"], None if pw is None else str(pw), str(path))


def credentials_too_open(path: Path) -> bool:
    """True when group or others may read the credentials file."""
    try:
        return bool(path.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO))
    except OSError:
        return False


def add_broker_arguments(p: argparse.ArgumentParser, default: str | None) -> None:
    """``--broker`` and the MQTT security options, the same on every command."""
    p.add_argument(
        "--broker",
        metavar="URL",
        default=default,
        help="MQTT broker mqtt://HOST:PORT or mqtts://HOST:PORT (TLS)"
        + (f" (default {default})" if default else ""),
    )
    p.add_argument(
        "--mqtt-credentials",
        type=Path,
        metavar="FILE",
        help=f"YAML file with username and password (env {ENV_CREDENTIALS}; or "
        f"{ENV_USERNAME}/{ENV_PASSWORD}); never put a password on the command line",
    )
    p.add_argument(
        "--mqtt-ca",
        type=Path,
        metavar="FILE",
        help=f"CA certificate of the broker for mqtts:// (env {ENV_CA}; default: system CAs)",
    )
    p.add_argument(
        "--mqtt-cert",
        type=Path,
        metavar="FILE",
        help=f"client certificate for mqtts:// (env {ENV_CERT})",
    )
    p.add_argument(
        "--mqtt-key",
        type=Path,
        metavar="FILE",
        help=f"private key of --mqtt-cert (env {ENV_KEY})",
    )


def broker_from_args(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> BrokerSpec:
    """The broker of ``add_broker_arguments``' options, with the environment as fallback."""
    return broker_spec(
        args.broker,
        credentials=args.mqtt_credentials,
        ca_file=args.mqtt_ca,
        cert_file=args.mqtt_cert,
        key_file=args.mqtt_key,
        env=env,
    )


def broker_spec(
    url: str,
    *,
    credentials: Path | None = None,
    ca_file: Path | None = None,
    cert_file: Path | None = None,
    key_file: Path | None = None,
    env: Mapping[str, str] | None = None,
) -> BrokerSpec:
    """A BrokerSpec from a URL, the options and the environment (options win)."""
    e = os.environ if env is None else env
    spec = parse_broker_url(url)
    cred = credentials or (Path(e[ENV_CREDENTIALS]) if e.get(ENV_CREDENTIALS) else None)
    if cred is not None:
        auth = read_credentials(cred)
        if spec.auth.username and spec.auth.username != auth.username:
            raise ConfigError(
                "--broker",
                f"the URL names user {spec.auth.username!r} but {cred} is for {auth.username!r}",
            )
        spec = spec.with_auth(auth)
    elif e.get(ENV_USERNAME):
        spec = spec.with_auth(MqttAuth(e[ENV_USERNAME], e.get(ENV_PASSWORD), "environment"))
    elif spec.auth.username and e.get(ENV_PASSWORD):
        spec = spec.with_auth(MqttAuth(spec.auth.username, e[ENV_PASSWORD], "environment"))

    def path(v: Path | None, name: str) -> Path | None:
        return v if v is not None else (Path(e[name]) if e.get(name) else None)

    ca, cert, key = path(ca_file, ENV_CA), path(cert_file, ENV_CERT), path(key_file, ENV_KEY)
    if (ca or cert or key) and not spec.tls:
        which = "--mqtt-ca" if ca else "--mqtt-cert" if cert else "--mqtt-key"
        raise ConfigError(which, f"given for {spec.url}, which is not TLS: use mqtts://")
    if key is not None and cert is None:
        raise ConfigError("--mqtt-key", "needs --mqtt-cert (the client certificate)")
    for name, p in (("--mqtt-ca", ca), ("--mqtt-cert", cert), ("--mqtt-key", key)):
        if p is not None and not p.is_file():
            raise ConfigError(name, f"no such file: {p}")
    return replace(spec, ca_file=ca, cert_file=cert, key_file=key)


def refusal_text(exc: BaseException, spec: BrokerSpec) -> str:
    """A broker error in words that say what to do: refused credentials, TLS failures."""
    text = str(exc)
    low = text.lower()
    who = spec.auth.username
    if "bad user" in low or "bad username" in low or "code:134" in low or "code:4]" in low:
        src = f" (from {spec.auth.source})" if spec.auth.source else ""
        return (
            f"the broker {spec.url} refused user {who!r}{src}: bad username or password"
            if who
            else f"the broker {spec.url} requires a username and password (--mqtt-credentials)"
        )
    if "not authori" in low or "code:135" in low or "code:5]" in low:
        if who:
            src = f" (from {spec.auth.source})" if spec.auth.source else ""
            return (
                f"the broker {spec.url} refused user {who!r}{src}: not authorised (a wrong "
                "username or password, or a user it does not accept)"
            )
        return f"the broker {spec.url} refused the connection: it needs --mqtt-credentials"
    if "certificate" in low or "ssl" in low or "tls" in low:
        return f"TLS with {spec.url} failed: {text} (check --mqtt-ca and the broker's host name)"
    return f"{spec.url}: {text}"


def is_refusal(exc: BaseException) -> bool:
    """True for errors that retrying will not fix (credentials, authorisation, TLS trust)."""
    low = str(exc).lower()
    return any(
        s in low for s in ("bad user", "not authori", "code:134", "code:135", "certificate verify")
    )


def no_delay(client: Any) -> bool:
    """Turn Nagle's algorithm off on a connected aiomqtt client's socket (paho-mqtt 2.x leaves
    it on). One small message every 20 ms on a socket whose peer delays its ACKs (Linux: up to
    40 ms when nothing goes back) was held in the kernel behind the previous one: the 25-35 ms
    tail of bearing frame → setpoint (benchmarks/bench_companion.py). False if there is no TCP
    socket to set (not connected, a WebSocket transport)."""
    import socket

    paho = getattr(client, "_client", None)
    sock = paho.socket() if paho is not None else None
    if sock is None or getattr(sock, "family", None) not in (socket.AF_INET, socket.AF_INET6):
        return False
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except OSError:
        return False
    return True


def _cork(sock: Any, on: bool) -> bool:
    import socket

    cork = getattr(socket, "TCP_CORK", None)
    if cork is None or sock is None:
        return False
    if getattr(sock, "family", None) not in (socket.AF_INET, socket.AF_INET6):
        return False
    try:
        sock.setsockopt(socket.IPPROTO_TCP, cork, 1 if on else 0)
    except OSError:
        return False
    return True


def publish_packets(batch: Sequence[tuple[str, bytes]]) -> bytes:
    """The MQTT 3.1.1 QoS-0 PUBLISH packets of ``batch``, concatenated: what paho-mqtt builds
    for each (fixed header 0x30, remaining length, topic, payload; no packet id at QoS 0).
    ``ValueError`` for a topic paho would refuse (empty, a wildcard, over 65,535 bytes)."""
    out = bytearray()
    for topic, payload in batch:
        t = topic.encode()
        if not t or b"+" in t or b"#" in t or len(t) > 65535:
            raise ValueError(f"cannot publish to {topic!r}")
        n = 2 + len(t) + len(payload)
        if n > 268_435_455:
            raise ValueError("packet too large")
        out.append(0x30)
        while True:  # the remaining length, 7 bits per byte
            b, n = n % 128, n // 128
            out.append(b | 0x80 if n else b)
            if not n:
                break
        out += len(t).to_bytes(2, "big")
        out += t
        out += payload
    return bytes(out)


def raise_if_cancelling() -> None:
    """Raise ``CancelledError`` if the running task has been asked to stop.

    On Python 3.11 ``asyncio.wait_for``, which every aiomqtt publish and subscribe awaits
    through, returns the result instead of raising when its task is cancelled in the same
    loop turn as the awaited operation completes (CPython gh-86296, fixed in 3.12). The
    cancellation is then lost, and a loop that goes back to waiting on its queue never ends:
    ``sitl-shim`` sometimes ignored SIGTERM this way, its publisher stuck on an empty queue.
    Call this after such an await in any loop that is stopped by cancelling it."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


async def publish_batch(client: Any, batch: Sequence[tuple[str, bytes]]) -> None:
    """Publish QoS-0 ``(topic, payload)`` messages in order, written to the socket together.

    On an MQTT 3.1.1 connection the batch's packets (``publish_packets``) go to paho as one
    outgoing packet: one ``send`` for the batch, in order with anything else paho sends, and
    one write confirmation to wait for instead of paho's per-message work (a message object,
    the packet, a publish callback building reason and properties objects). Otherwise each
    message is published by paho in turn, inside Linux TCP_CORK, which is released once the
    last is written (one bearing frame per vehicle per step went out as one segment each,
    every one a loopback delivery and a broker wakeup). Both put the same bytes on the wire.
    ``aiomqtt.MqttError`` as ``client.publish`` raises it; ``CancelledError`` if the task was
    cancelled meanwhile, even when the write was confirmed (``raise_if_cancelling``)."""
    if not batch:
        return
    import aiomqtt
    import paho.mqtt.client as paho_mqtt

    paho = client._client
    if len(batch) > 1 and _packets_supported(client, paho, paho_mqtt):
        if paho._sock is None:
            raise aiomqtt.MqttCodeError(paho_mqtt.MQTT_ERR_NO_CONN, "Could not publish message")
        data = publish_packets(batch)
        mid = paho._mid_generate()
        info = paho_mqtt.MQTTMessageInfo(mid)
        # paho writes it like a QoS-0 PUBLISH: confirmed (on_publish, mid) once all written
        confirmation = asyncio.Event()
        with client._pending_call(mid, confirmation, client._pending_publishes):
            rc = paho._packet_queue(paho_mqtt.PUBLISH, data, mid, 0, info)
            if rc != paho_mqtt.MQTT_ERR_SUCCESS:
                raise aiomqtt.MqttCodeError(rc, "Could not publish message")
            if not info.is_published():
                await client._wait_for(confirmation.wait(), timeout=None)
        raise_if_cancelling()
        return
    corked = len(batch) > 1 and _cork(paho.socket(), True)
    try:
        for topic, payload in batch[:-1]:
            info = paho.publish(topic, payload, qos=0)
            if info.rc != paho_mqtt.MQTT_ERR_SUCCESS:
                raise aiomqtt.MqttCodeError(info.rc, "Could not publish message")
        topic, payload = batch[-1]
        await client.publish(topic, payload, qos=0)
    finally:
        if corked:
            _cork(paho.socket(), False)
    raise_if_cancelling()


def _packets_supported(client: Any, paho: Any, paho_mqtt: Any) -> bool:
    """The batch-as-one-packet path needs MQTT 3.1.1 and the aiomqtt 2.x / paho 2.x
    internals it uses; with other versions ``publish_batch`` takes the per-message path."""
    return (
        getattr(paho, "_protocol", None) == paho_mqtt.MQTTv311
        and all(hasattr(paho, a) for a in ("_sock", "_mid_generate", "_packet_queue"))
        and all(hasattr(client, a) for a in ("_pending_call", "_pending_publishes", "_wait_for"))
        and hasattr(paho_mqtt, "MQTTMessageInfo")
    )


def direct_messages(
    client: Any, handlers: Mapping[str, Callable[[bytes], None]], log: logging.Logger
) -> bool:
    """Hand the messages of the exact topics of ``handlers`` to them as paho decodes them, on
    the event loop's read callback, instead of through aiomqtt's queue and message iterator
    (per message: an ``aiomqtt.Message``, a ``Topic``, a task and an ``asyncio.wait``); every
    other topic still goes to ``client.messages``. The order of the handled messages is the
    order they arrive in. A handler must not block; an exception in one is logged here, never
    let through to paho (it would end the connection). False if ``client`` has no paho client
    to attach to (then ``client.messages`` carries everything, as before)."""
    paho = getattr(client, "_client", None)
    fallback = getattr(paho, "on_message", None)
    if paho is None or fallback is None:
        return False
    by_topic = {t.encode(): h for t, h in handlers.items()}

    def on_message(c: Any, userdata: Any, message: Any) -> None:
        handler = by_topic.get(message._topic)
        if handler is None:
            fallback(c, userdata, message)
            return
        try:
            handler(message.payload)
        except Exception:
            log.exception("error handling a message on %s (ignored)", message.topic)

    paho.on_message = on_message
    return True
