"""A thin wrapper over a Zenoh session that speaks FewHug's codec and counts everything.

Every process talks to the bus only through ``Bus``: publish/subscribe of codec
messages, queryables, liveliness. Input that fails to decode is counted in
``fewhug_bus_malformed_dropped_total{reason}``, logged once per sender key, and
dropped: no callback ever sees it and nothing crashes.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Callable

import zenoh
import zenoh.ext as zext

from fewhug.bus import metrics, tls
from fewhug.bus.codec import CodecError, decode, encode
from fewhug.bus.keys import KeySpace

log = logging.getLogger("fewhug.bus")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


WAIT_SAYING_S = 10.0
"""A service still without a router after this long says so in its log, and goes on waiting."""
RECONNECT = '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}'


def zenoh_config(mode: str = "client", connect: str | None = DEFAULT_ENDPOINT, listen: str | None = None,
                 config_file: str | None = None, connect_timeout_s: float | None = None,
                 user: tuple[str, str] | None = None, users_file: str | None = None,
                 access_control: dict | None = None, tls_files: tls.TlsFiles | None = None) -> zenoh.Config:
    """Client by default. A Zenoh config file (TLS, user/password) is the base when given.
    ``connect_timeout_s``: fail to open after that long without a router (None: services wait for it).
    ``user``: (name, password) a client authenticates with; a router's ``users_file`` (Zenoh's usrpwd
    dictionary) admits only those users and ``access_control`` (``fewhug.bus.access``) holds each to its part.
    ``tls_files``: mutual TLS (``fewhug.bus.tls``): a router's certificate, or the client's own."""
    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    cfg.insert_json5("mode", f'"{mode}"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user[0]))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(user[1]))
    if users_file is not None:
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(users_file))
    if access_control is not None:
        cfg.insert_json5("access_control", json.dumps(access_control))
    if tls_files is not None:
        for name, value in tls.zenoh_settings(tls_files, listening=mode == "router").items():
            cfg.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    if connect and mode != "router":
        cfg.insert_json5("connect/endpoints", f'["{connect}"]')
        timeout_ms = -1 if connect_timeout_s is None else int(connect_timeout_s * 1000)
        cfg.insert_json5("connect/timeout_ms", str(timeout_ms))  # -1: wait for the router instead of failing
        if not config_file:  # a user's file keeps its own retry
            # Zenoh retries a lost router at 1 s, 2 s, then every 4 s: a restarted router would wait up to
            # 4 s for its clients. Every 0.1-0.5 s on loopback costs nothing and brings them back within 0.5 s.
            cfg.insert_json5("connect/retry", RECONNECT)
    if listen:
        cfg.insert_json5("listen/endpoints", f'["{listen}"]')
    return cfg


class Bus:
    _open: set["Bus"] = set()  # so a crashing service can still close its sessions (see close_all)

    def __init__(self, keys: KeySpace, config: zenoh.Config, max_message_bytes: int = 64 * 1024 * 1024,
                 spec=None):
        """``spec``: a ``fewhug.bus.spec.RunSpec``; messages that do not fit the run are dropped too."""
        self.keys = keys
        self.spec = spec
        self.max_message_bytes = max_message_bytes
        self.session = zenoh.open(config)
        self._entities: list = []
        self._warned: set = set()
        self._lock = threading.Lock()
        Bus._open.add(self)

    # -- publishing ----------------------------------------------------------------
    def _sendable(self, key: str, data: bytes) -> bool:
        """Whether a message is within the size every receiver takes; one that is not is counted (reason
        ``oversize``, as its receivers would), logged once per key and not sent."""
        if len(data) <= self.max_message_bytes:
            return True
        metrics.BUS_MALFORMED.labels("oversize").inc()
        with self._lock:
            first = ("out", key) not in self._warned
            self._warned.add(("out", key))
        if first:
            log.error("not sending a %d-byte message on %s: over bus limit %d", len(data), key, self.max_message_bytes)
        return False

    def publish(self, key: str, msg, block: bool = False) -> None:
        """Encode and put. ``block=True`` (congestion control BLOCK) for what must not be dropped."""
        data = encode(msg)
        if not self._sendable(key, data):
            return
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.session.put(key, data, congestion_control=cc)
        metrics.BUS_MESSAGES_OUT.labels(msg.TYPE).inc()
        metrics.BUS_BYTES_OUT.inc(len(data))

    def reliable_publisher(self, key: str, cache: int = 10_000) -> "ReliablePublisher":
        """For what must survive a router restart (trajectories, answers): Zenoh's advanced
        publisher keeps the last ``cache`` samples, and advanced subscribers recover misses."""
        pub = zext.declare_advanced_publisher(
            self.session, key, congestion_control=zenoh.CongestionControl.BLOCK,
            cache=zext.CacheConfig(max_samples=cache),
            # (the stubs ask for both options; Zenoh takes exactly one of heartbeat / sporadic_heartbeat)
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=0.5),  # type: ignore[call-arg]
            publisher_detection=True)
        self._entities.append(pub)
        return ReliablePublisher(pub, lambda data: self._sendable(key, data))

    # -- receiving -----------------------------------------------------------------
    def _decode(self, key: str, data: bytes, part: str = "put"):
        metrics.BUS_BYTES_IN.inc(len(data))
        try:
            msg = decode(data, self.max_message_bytes)
            wrong = self.keys.wrong_type(key, msg, part)
            if wrong is not None:
                raise wrong
            problem = self.spec.explain(msg) if self.spec is not None else None
            if problem is not None:
                raise CodecError(problem.split(":", 1)[0], f"{msg.TYPE}: {problem}")
            wrong = self.keys.wrong_sender(key, msg)  # what names its sender comes on that sender's key only
            if wrong is not None:
                raise wrong
        except CodecError as e:
            metrics.BUS_MALFORMED.labels(e.reason).inc()
            with self._lock:
                first = key not in self._warned
                self._warned.add(key)
            if first:  # once per sender key, so a broken sender cannot flood the log
                log.warning("dropped malformed message on %s: %s", key, e)
            return None
        metrics.BUS_MESSAGES_IN.labels(msg.TYPE).inc()
        return msg

    def subscribe(self, key_expr: str, callback: Callable[[str, object], None], reliable: bool = False) -> None:
        """``callback(key, msg)`` on a Zenoh thread for every well-formed message.

        ``reliable``: an advanced subscriber that recovers samples missed while the router was
        away (pair it with ``reliable_publisher``; recovered repeats are the consumer's to dedup).
        """

        def on_payload(key: str, data: bytes) -> None:
            msg = self._decode(key, data)
            if msg is not None:
                callback(key, msg)

        self.subscribe_raw(key_expr, on_payload, reliable)

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None], reliable: bool = False,
                      on_miss: Callable[[int], None] | None = None) -> None:
        """``callback(key, payload bytes)``, undecoded (the recorder keeps payloads as they are).
        ``reliable`` as for ``subscribe`` (it also replays what late-detected publishers still cache);
        ``on_miss(n)``: n samples a publisher sent that could not be recovered."""

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                callback(key, sample.payload.to_bytes())
            except Exception:  # a bug in a handler must not kill the zenoh thread
                log.exception("handler for %s failed", key)

        if reliable:
            sub = zext.declare_advanced_subscriber(
                self.session, key_expr, on_sample, history=zext.HistoryConfig(detect_late_publishers=True),
                # (as above: one of heartbeat / periodic_queries, whatever the stubs say)
                recovery=zext.RecoveryConfig(heartbeat=True), subscriber_detection=True)  # type: ignore[call-arg]
            if on_miss is not None:
                self._entities.append(sub.sample_miss_listener(lambda miss: on_miss(int(miss.nb))))
            self._entities.append(sub)
        else:
            self._entities.append(self.session.declare_subscriber(key_expr, on_sample))

    def queryable(self, key_expr: str, handler: Callable, with_key: bool = False) -> None:
        """Serve ``handler(request_msg) -> reply_msg`` (request None when the query had no payload);
        ``with_key``: ``handler(query_key, request_msg)``, for key expressions with wildcards."""

        def on_query(query: zenoh.Query) -> None:
            request = None
            if query.payload is not None:
                request = self._decode(str(query.key_expr), query.payload.to_bytes(), "request")
                if request is None:
                    query.reply_err(b"malformed request")
                    return
            try:
                reply = handler(str(query.key_expr), request) if with_key else handler(request)
            except Exception as e:
                log.exception("queryable %s failed", key_expr)
                query.reply_err(str(e).encode())
                return
            if reply is not None:
                data = encode(reply)
                metrics.BUS_MESSAGES_OUT.labels(reply.TYPE).inc()
                metrics.BUS_BYTES_OUT.inc(len(data))
                # on its own key when the query was for many (control/actor/*/state): Zenoh keeps one reply
                # per key, so every answerer must use its own
                query.reply(key_expr if "*" not in key_expr else query.key_expr, data)

        self._entities.append(self.session.declare_queryable(key_expr, on_query))

    def query(self, key: str, msg=None, timeout: float = 1.0):
        """The first good reply to a get, or None (no queryable, timeout, error or malformed reply)."""
        payload = encode(msg) if msg is not None else None
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                out = self._decode(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), "reply")
                if out is not None:
                    return out
        return None

    def query_all(self, key_expr: str, msg=None, timeout: float = 1.0) -> list:
        """Every good reply to a get (every queryable matching ``key_expr`` answers once)."""
        payload = encode(msg) if msg is not None else None
        out = []
        for reply in self.session.get(key_expr, payload=payload, timeout=timeout):
            if reply.ok is not None:
                decoded = self._decode(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), "reply")
                if decoded is not None:
                    out.append(decoded)
        return out

    # -- liveliness ----------------------------------------------------------------
    def declare_alive(self, role: str, ident: str, metrics_port: int | None = None) -> None:
        self._entities.append(self.session.liveliness().declare_token(self.keys.alive(role, ident, metrics_port)))

    def alive(self, timeout: float = 1.0) -> list[tuple[str, str, int | None]]:
        """(role, id, metrics port) of every liveliness token on this run's bus (one of another shape than
        ``KeySpace.alive``'s is left out)."""
        out = []
        for reply in self.session.liveliness().get(self.keys.all_alive, timeout=timeout):
            if reply.ok is not None:
                try:
                    out.append(self.keys.parse_alive(str(reply.ok.key_expr)))
                except ValueError:
                    pass
        return out

    def close(self) -> None:
        if self not in Bus._open:
            return
        Bus._open.discard(self)
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:
                pass
        self._entities.clear()
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def close_all() -> None:
    """Close every Bus still open: a Zenoh session left open with callbacks hangs the process at exit."""
    for bus in list(Bus._open):
        bus.close()


class ReliablePublisher:
    def __init__(self, publisher, sendable: Callable[[bytes], bool]):
        self._publisher, self._sendable = publisher, sendable

    def publish(self, msg) -> None:
        data = encode(msg)
        if not self._sendable(data):
            return
        self._publisher.put(data)
        metrics.BUS_MESSAGES_OUT.labels(msg.TYPE).inc()
        metrics.BUS_BYTES_OUT.inc(len(data))


def bus_from_config(bus_cfg, mode: str = "client", listen: str | None = None, spec=None,
                    connect_timeout_s: float | None = None, identity: str = "observer",
                    ident: str | None = None) -> Bus:
    """A Bus for one process of a run, from the run's BusConfig (``spec``: the run's RunSpec).

    With ``bus.credentials`` a client connects as ``identity`` (its role: ``fewhug.bus.access``; an actor or a
    labeller as the user of the host that owns its id ``ident``), and a router admits only the file's users and
    applies the rules of its roles and hosts to this run's keys. With ``bus.tls_dir``
    the link is mutual TLS: a client presents the certificate of the user it connects as, and the router's
    rules name certificates too (with credentials as well: a client needs the password and the certificate
    of one user)."""
    from fewhug.bus import access
    from fewhug.bus.keys import KeySpace

    keys = KeySpace(bus_cfg.run_id or "default")
    connect = None if mode == "router" else bus_cfg.connect or DEFAULT_ENDPOINT
    user = users = acl = None
    creds = access.read_credentials(bus_cfg.credentials) if bus_cfg.credentials else None
    # first, so that a TLS folder that does not fit fails before a users file is written
    me = tls.ROUTER if mode == "router" else creds.user(identity, ident) if creds else None
    tls_files = _tls_files(bus_cfg, listen if mode == "router" else connect, me)
    by_certificate = ("cert_common_names",) if tls_files else ()  # the rules know users by these too
    if creds is not None:
        if mode == "router":
            users = access.users_file(creds)
            acl = access.access_control(keys, creds.hosts, names=("usernames", *by_certificate))
        else:
            user = creds.login(identity, ident)

    def open_bus(timeout_s):
        return Bus(keys, zenoh_config(mode, connect=connect, listen=listen, config_file=bus_cfg.zenoh_config,
                                      connect_timeout_s=timeout_s, user=user, users_file=users,
                                      access_control=acl, tls_files=tls_files), spec=spec)

    try:
        if mode == "router" or connect_timeout_s is not None:
            return open_bus(connect_timeout_s)
        try:  # a service waits for its router as long as it takes, but says so once
            return open_bus(WAIT_SAYING_S)
        except zenoh.ZError:
            who = f" as {user[0]}" if user else ""
            log.warning("no router at %s admits this process%s yet (not up, or it refuses these credentials); "
                        "waiting", connect, who)
            return open_bus(None)
    finally:
        if users is not None:
            os.unlink(users)  # Zenoh has read it; no password file is left lying in /tmp


def _tls_files(bus_cfg, endpoint: str | None, name: str | None) -> tls.TlsFiles | None:
    """The certificate files of ``name`` (the router, or the user a client connects as) when ``bus.tls_dir`` is
    set (the endpoint must then be tls/); without it, one warning when the endpoint is plain TCP to another host."""
    if not bus_cfg.tls_dir:
        tls.warn_if_plain_tcp(endpoint)
        return None
    if not bus_cfg.credentials or name is None:  # they say which user a process is, and what a host's user owns
        raise tls.TlsError("bus.tls_dir goes with bus.credentials: a client connects with the password and the "
                           "certificate of its user, and the router's rules want both")
    if not (endpoint or "").startswith("tls/"):
        raise tls.TlsError(f"bus.tls_dir is set, but the bus endpoint {endpoint} is not tls/HOST:PORT "
                           f"(--bus.connect tls/..., and the router's --listen tls/...)")
    return tls.files_for(bus_cfg.tls_dir, name)


class Deduplicator:
    """Drops repeats of (sender, seq): resends after a reconnect must not count twice."""

    def __init__(self, kind: str):
        self.kind = kind
        self._seen: dict[str, set[int]] = {}
        self._lock = threading.Lock()

    def first_time(self, sender: str, seq: int) -> bool:
        with self._lock:
            seen = self._seen.setdefault(sender, set())
            if seq in seen:
                metrics.BUS_DUPLICATES.labels(self.kind).inc()
                return False
            seen.add(seq)
            return True
