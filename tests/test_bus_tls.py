"""Mutual TLS on a real listener: ``fewhug credentials --tls`` makes the certificates, ``fewhug router``
listens on tls/127.0.0.1 with them, and clients come in through ``fewhug.bus.session``.

A client with its user's certificate gets its keys through; one without a certificate, or with one from
another CA, is not admitted; one role's (or host's) certificate cannot do another's job, and the rules want
the password and the certificate of one user: a stolen password without its certificate does nothing."""

import json
import logging
import os
import socket
import stat
import subprocess
import sys
import time

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from helpers import free_port, stop_process, wait_until

from fewhug.bus import access, tls
from fewhug.bus.keys import KeySpace
from fewhug.bus.session import Bus, bus_from_config, zenoh_config
from fewhug.cli import main
from fewhug.config import BusConfig

RUN = "tls1"
KEYS = KeySpace(RUN)
HOSTS = ["--actor-host", "labA:actor-0", "--actor-host", "labB:actor-1"]
USERS = [*(access.username(who) for who in access.IDENTITIES), "fewhug-host-labA", "fewhug-host-labB"]


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _common_name(cert: x509.Certificate) -> str:
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def test_the_command_makes_a_ca_a_router_certificate_and_one_per_user(tmp_path):
    out, tls_dir = tmp_path / "credentials.json", tmp_path / "tls"
    cmd = [sys.executable, "-m", "fewhug.cli", "credentials", str(out), *HOSTS, "--tls", str(tls_dir),
           "--router-host", "router.example.org", "--router-host", "10.1.2.3"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    ca = _cert(tls_dir / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for user in USERS:
        cert = _cert(tls_dir / f"{user}.pem")
        assert _common_name(cert) == user  # the name the router's rules know the user by
        cert.verify_directly_issued_by(ca)
        assert ExtendedKeyUsageOID.CLIENT_AUTH in cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    router = _cert(tls_dir / "router.pem")
    router.verify_directly_issued_by(ca)
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(names.get_values_for_type(x509.DNSName)) == {"localhost", "router.example.org"}
    assert {str(ip) for ip in names.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.1.2.3"}
    for key in [tls_dir / "ca.key", tls_dir / "router.key", *(tls_dir / f"{u}.key" for u in USERS)]:
        assert stat.S_IMODE(os.stat(key).st_mode) == 0o600, key

    # never replaced without --force: nothing is written, the old CA stands
    before = {p.name: p.read_bytes() for p in tls_dir.iterdir()}
    out.unlink()  # (only the certificates are left to refuse on)
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "exist" in again.stderr and "--force" in again.stderr, again.stderr
    assert not out.exists() and {p.name: p.read_bytes() for p in tls_dir.iterdir()} == before
    assert main(["credentials", str(out), *HOSTS, "--tls", str(tls_dir), "--force"]) == 0
    assert (tls_dir / "ca.pem").read_bytes() != before["ca.pem"]


# -- a real TLS listener ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def certificates(tmp_path_factory):
    """(credentials file, the run's TLS folder, another CA's folder), made by ``fewhug credentials``."""
    root = tmp_path_factory.mktemp("tls")
    assert main(["credentials", str(root / "credentials.json"), *HOSTS, "--tls", str(root / "tls")]) == 0
    assert main(["credentials", str(root / "other.json"), *HOSTS, "--tls", str(root / "other-ca")]) == 0
    return root / "credentials.json", root / "tls", root / "other-ca"


def _accepting(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


@pytest.fixture
def tls_router(certificates, tmp_path):
    """``fewhug router`` on tls/127.0.0.1:PORT with the credentials and the TLS folder; ``connect(identity, ident)``
    a Bus of that identity (an actor: of the host that owns ``ident``) with its password and certificate."""
    creds, tls_dir, _ = certificates
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    bus_cfg = BusConfig(connect=endpoint, run_id=RUN, tls_dir=str(tls_dir), credentials=str(creds))
    log = tmp_path / "router.log"  # its output, and Zenoh's TLS refusals: a line per attempt (RUST_LOG, on stdout)
    cmd = [sys.executable, "-m", "fewhug.cli", "router", "--bus.run-id", RUN, "--bus.credentials", str(creds),
           "--bus.tls-dir", str(tls_dir), "--listen", endpoint]
    with open(log, "w") as log_file:
        router = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT,
                                  env={**os.environ, "RUST_LOG": "zenoh_link_tls=warn"})
    opened: list = []

    def connect(identity, ident=None):
        bus = bus_from_config(bus_cfg, connect_timeout_s=60.0, identity=identity, ident=ident)
        opened.append(bus)
        return bus

    connect.endpoint, connect.passwords = endpoint, access.read_credentials(creds).passwords()
    connect.log = lambda: log.read_text(errors="replace")
    try:
        assert wait_until(lambda: _accepting(port) or router.poll() is not None, 120.0)
        assert router.poll() is None, connect.log()
        yield connect
    finally:
        for bus in opened:
            bus.close()
        stop_process(router)


def _sent_until_seen(sender, key: str, payload: bytes, seen: set, before=()) -> bool:
    """Put ``payload`` on ``key`` (after the ``(key, payload)`` puts in ``before``) until the reader saw it: a put
    made before the router knew the reader's subscriber is not delivered."""
    for _ in range(30):
        for other_key, other in before:
            sender.put(other_key, other)
        sender.put(key, payload)
        if wait_until(lambda: (key, payload) in seen, 2.0):
            return True
    return False


def _reader(bus: Bus) -> set:
    seen: set = set()
    bus.subscribe_raw(KEYS.everything, lambda key, data: seen.add((key, data)))
    return seen


def test_a_role_with_its_certificate_gets_its_keys_through_and_no_others(tls_router):
    seen = _reader(tls_router("observer"))
    # the learner's weights reach an observer
    assert _sent_until_seen(tls_router("learner").session, KEYS.policy, b"weights from the learner", seen)

    # labA's actor publishes its trajectories, and neither policy weights nor labB's actor's trajectories: the
    # refused puts are sent first on the same session, so once its own trajectory is in, they would have been too
    actor = tls_router("actor", "actor-0").session
    forged = [(KEYS.policy, b"weights from an actor"), (KEYS.trajectory("actor-1"), b"labB's, from labA")]
    assert _sent_until_seen(actor, KEYS.trajectory("actor-0"), b"labA's own trajectory", seen, before=forged)
    time.sleep(0.5)  # (absence within a bound, past the condition that it would have come by)
    assert not set(forged) & seen


def _session(router, user: str, password_of: str, tls_settings: dict, timeout_s: float = 60.0) -> zenoh.Session:
    """A client session with these TLS settings, as ``user`` with the password of ``password_of``."""
    cfg = zenoh_config(connect=router.endpoint, connect_timeout_s=timeout_s,
                       user=(user, router.passwords[password_of]))
    for name, value in tls_settings.items():
        cfg.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    return zenoh.open(cfg)


def test_a_password_without_its_certificate_cannot_do_that_users_job(tls_router, certificates):
    """One host's certificate with the learner's password (stolen, say), and the learner's certificate with a
    host's password: admitted (each part is good), but each sends as neither user."""
    _, tls_dir, _ = certificates
    seen = _reader(tls_router("observer"))
    learner, host = access.username("learner"), "fewhug-host-labA"
    mixed = [_session(tls_router, user, user, tls.zenoh_settings(tls.files_for(tls_dir, cert), listening=False))
             for user, cert in ((learner, host), (host, learner))]
    try:
        for _ in range(3):
            for s in mixed:
                s.put(KEYS.policy, b"weights, mixed")
                s.put(KEYS.trajectory("actor-0"), b"trajectory, mixed")
        # what the real users send gets through meanwhile
        assert _sent_until_seen(tls_router("learner").session, KEYS.policy, b"real weights", seen)
        assert _sent_until_seen(tls_router("actor", "actor-0").session, KEYS.trajectory("actor-0"), b"real", seen)
        time.sleep(1.0)
        assert not {key for key, data in seen if b"mixed" in data}
    finally:
        for s in mixed:
            s.close()


def test_without_a_certificate_or_with_another_cas_one_a_client_is_not_admitted(tls_router, certificates):
    _, tls_dir, other_ca = certificates
    learner = access.username("learner")
    own = tls.files_for(tls_dir, learner)
    # the learner's password and certificate are admitted ...
    _session(tls_router, learner, learner, tls.zenoh_settings(own, listening=False)).close()
    # ... and its password alone, or with another CA's learner certificate, is not; each trusts the router's
    # CA, so it is the router that says no
    foreign = tls.files_for(other_ca, learner)
    refused = {"no certificate": {"root_ca_certificate": str(own.ca)},
               "another CA's certificate": {**tls.zenoh_settings(foreign, listening=False),
                                            "root_ca_certificate": str(own.ca)}}
    for why, settings in refused.items():
        with pytest.raises(zenoh.ZError):
            _session(tls_router, learner, learner, settings, timeout_s=5.0).close()
            pytest.fail(f"admitted with {why}")
    for reason in ("peer sent no certificates", "invalid peer certificate"):  # rustls, in the router's log
        assert wait_until(lambda: reason in tls_router.log(), 30.0), tls_router.log()[-2000:]
    # and plain TCP to the TLS port gets nowhere
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(connect="tcp" + tls_router.endpoint[3:], connect_timeout_s=3.0,
                                user=(learner, tls_router.passwords[learner]))).close()


# -- settings that cannot work, and plain TCP across hosts -----------------------------------------
def test_a_tls_folder_needs_credentials_a_tls_endpoint_and_the_users_files(tmp_path, certificates):
    creds, tls_dir, _ = certificates
    with pytest.raises(tls.TlsError, match="goes with bus.credentials"):
        bus_from_config(BusConfig(connect="tls/127.0.0.1:7447", tls_dir=str(tls_dir)), identity="learner")
    with pytest.raises(tls.TlsError, match="not tls/HOST:PORT"):
        bus_from_config(BusConfig(connect="tcp/127.0.0.1:7447", tls_dir=str(tls_dir), credentials=str(creds)),
                        identity="learner")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(tls.TlsError, match="fewhug-host-labB.pem"):
        bus_from_config(BusConfig(connect="tls/127.0.0.1:7447", tls_dir=str(empty), credentials=str(creds)),
                        identity="actor", ident="actor-1")


@pytest.mark.parametrize("endpoint", ["tcp/10.0.0.5:7447", "tcp/router.example.org:7447", "tcp/0.0.0.0:7447",
                                      "tcp/[2001:db8::1]:7447"])
def test_plain_tcp_to_another_host_is_warned_about(endpoint):
    warning = tls.plain_tcp_warning(endpoint)
    assert warning and "clear" in warning and "--bus.tls-dir" in warning and "tls/HOST:PORT" in warning


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447",
                                      "tls/10.0.0.5:7447", None])
def test_loopback_and_tls_are_not(endpoint):
    assert tls.plain_tcp_warning(endpoint) is None


def test_the_warning_is_one_line_once_per_process(monkeypatch, caplog):
    monkeypatch.setattr(tls, "_warned", False)
    with caplog.at_level(logging.WARNING, logger="fewhug.bus"):
        for _ in range(2):  # two sessions to a host that is not there (192.0.2.0/24 is never routed)
            with pytest.raises(zenoh.ZError):
                bus_from_config(BusConfig(connect=f"tcp/192.0.2.1:{free_port()}"), connect_timeout_s=0.5)
        tls.warn_if_plain_tcp("tcp/10.0.0.5:7447")
    lines = [r.getMessage() for r in caplog.records if "plain TCP" in r.getMessage()]
    assert len(lines) == 1 and "\n" not in lines[0] and "192.0.2.1" in lines[0], lines


def test_fewhug_run_over_mutual_tls_with_a_user_per_host(tmp_path):
    """The whole run on one machine over tls/, every role with its own certificate: it trains to its budget,
    and run_config.json lets other commands join from anywhere (absolute paths, the tls/ endpoint)."""
    creds, certs, out = tmp_path / "creds.json", tmp_path / "certs", tmp_path / "out"
    assert main(["credentials", str(creds), "--actor-host", "h0:actor-0", "--actor-host", "h1:actor-1",
                 "--labeller-host", "lab:synthetic-0", "--tls", str(certs)]) == 0
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps", "2000",
           "--bus.connect", f"tls/127.0.0.1:{free_port()}", "--bus.credentials", str(creds), "--bus.tls-dir",
           str(certs.relative_to(tmp_path)), "--out", str(out), "--no-progress",
           "--policy.net.hidden-sizes", "16", "--selector.net.hidden-sizes", "16"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] >= 2000 and summary["restarts"] == {}
    bus = json.loads((out / "run_config.json").read_text())["bus"]
    assert bus["connect"].startswith("tls/") and bus["tls_dir"] == str(certs) and bus["credentials"] == str(creds)
    # without the credentials its certificates were named after, a TLS run is refused before anything starts
    without = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--bus.tls-dir", str(certs),
               "--out", str(tmp_path / "no-creds")]
    refused = subprocess.run(without, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "bus.tls_dir: give the --bus.credentials FILE" in refused.stderr
