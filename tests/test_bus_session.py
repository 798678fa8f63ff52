"""The Bus wrapper over a real Zenoh router on a free loopback port."""

import socket
import threading

import numpy as np
import pytest
from helpers import free_port, wait_until

from fewhug.bus import metrics
from fewhug.bus.codec import BreadcrumbReply, BreadcrumbRequest, SelectorControl
from fewhug.bus.keys import KeySpace
from fewhug.bus.session import Bus, zenoh_config


@pytest.fixture()
def bus_pair():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = KeySpace("test")
    router = Bus(keys, zenoh_config("router", listen=endpoint))
    a = Bus(keys, zenoh_config("client", connect=endpoint))
    b = Bus(keys, zenoh_config("client", connect=endpoint))
    yield keys, a, b
    for bus in (a, b, router):
        bus.close()


def test_publish_subscribe_and_malformed_input_is_counted_and_dropped(bus_pair):
    keys, a, b = bus_pair
    got = []
    event = threading.Event()

    def on_msg(key, msg):
        got.append(msg)
        event.set()

    b.subscribe(keys.selector_control, on_msg)
    before = metrics.BUS_MALFORMED.labels("malformed")._value.get()
    # publish until the subscription is live, then a burst of garbage, then one good message
    assert wait_until(lambda: (a.publish(keys.selector_control, SelectorControl("pin", 1)), event.is_set())[1], 60)
    got.clear()
    for _ in range(5):
        a.session.put(keys.selector_control, b"\xc1garbage")
    a.publish(keys.selector_control, SelectorControl("promote", 7), block=True)
    assert wait_until(lambda: any(m.version == 7 for m in got), 60)
    assert wait_until(lambda: metrics.BUS_MALFORMED.labels("malformed")._value.get() >= before + 5, 60)
    assert all(isinstance(m, SelectorControl) for m in got)


def test_queryable_round_trip_and_no_queryable(bus_pair):
    keys, a, b = bus_pair
    b.queryable(keys.breadcrumb, lambda req: BreadcrumbReply(breadcrumb=req.goal + 1, selector_version=3))
    req = BreadcrumbRequest("a0", np.zeros(2, np.float32))
    assert wait_until(lambda: a.query(keys.breadcrumb, req, timeout=0.5) is not None, 60)
    reply = a.query(keys.breadcrumb, req)
    assert reply.breadcrumb.tolist() == [1.0, 1.0] and reply.selector_version == 3
    assert a.query(keys.selector_distance(99), req, timeout=0.2) is None


def test_a_message_of_the_wrong_type_for_its_key_is_counted_and_dropped(bus_pair):
    """Each key carries one message type (KeySpace.message_type): a well-formed message of another type
    (a SelectorControl on the policy key, a BreadcrumbRequest to the distance queryable, a wrong reply)
    never reaches the callback, and is counted as wrong_type."""
    keys, a, b = bus_pair
    counted = metrics.BUS_MALFORMED.labels("wrong_type")._value.get
    before = counted()
    got = []
    b.subscribe(keys.policy, lambda key, msg: got.append(msg))
    assert wait_until(lambda: (a.publish(keys.policy, SelectorControl("pin", 1)), counted() > before)[1], 60)
    assert got == []
    asked = []
    b.queryable(keys.selector_distance(3), lambda req: asked.append(req))
    b.queryable(keys.breadcrumb, lambda req: SelectorControl("pin", 2))  # answers with the wrong type
    req = BreadcrumbRequest("a0", np.zeros(2, np.float32))
    now = counted()
    assert wait_until(lambda: a.query(keys.selector_distance(3), req, timeout=0.5) is None and counted() > now, 60)
    assert asked == []
    now = counted()
    assert wait_until(lambda: a.query(keys.breadcrumb, req, timeout=0.5) is None and counted() > now, 60)


def test_liveliness_carries_role_and_metrics_port(bus_pair):
    keys, a, b = bus_pair
    a.declare_alive("actor", "a0", 9123)
    assert wait_until(lambda: ("actor", "a0", 9123) in b.alive(), 60)


def test_reliable_messages_survive_a_router_restart(tmp_path):
    """Kill the router process, publish during the outage, restart it: every message arrives, once after dedup."""
    import subprocess
    import sys

    from fewhug.bus.codec import LabelAnswer
    from fewhug.bus.session import Deduplicator

    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def start_router():
        return subprocess.Popen([sys.executable, "-m", "fewhug.cli", "router", "--listen", endpoint,
                                 "--bus.connect", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def port_open():
        host, port = endpoint[4:].split(":")
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            return False

    keys = KeySpace("restart")
    router = start_router()
    try:
        assert wait_until(port_open, 60)
        a = Bus(keys, zenoh_config("client", connect=endpoint))
        b = Bus(keys, zenoh_config("client", connect=endpoint))
        dedup, got = Deduplicator("label_answer"), []
        b.subscribe(keys.all_label_answers, lambda k, m: got.append(m.seq) if dedup.first_time(m.labeller_id, m.seq)
                    else None, reliable=True)
        pub = a.reliable_publisher(keys.label_answer("lab"))

        def answer(seq):
            return LabelAnswer("q", "lab", seq, "left", True, np.zeros(2), np.zeros(2), np.ones(2))

        assert wait_until(lambda: (pub.publish(answer(0)), 0 in got)[1], 60)
        for seq in range(1, 50):
            pub.publish(answer(seq))
        assert wait_until(lambda: len(got) == 50, 60)
        router.kill()
        router.wait()
        for seq in range(50, 100):  # published while no router exists
            pub.publish(answer(seq))
        router = start_router()
        assert wait_until(lambda: len(got) == 100, 120), sorted(set(range(100)) - set(got))
        assert sorted(got) == list(range(100))
        a.close()
        b.close()
    finally:
        router.kill()
        router.wait()


def test_every_drop_reason_is_known_to_the_metrics_from_the_start():
    """Each reason the codec, the key check and the run spec can give is a label of the malformed counter
    at 0 from the start (so the dashboard's dropped-messages panel has its series before the first drop)."""
    import re
    from pathlib import Path

    source = "".join(p.read_text() for p in (Path(metrics.__file__).parent).glob("*.py"))
    reasons = set(re.findall(r'(?:CodecError|SpecError)\("([a-z_]+)"', source))
    assert reasons and reasons == set(metrics.DROP_REASONS), reasons ^ set(metrics.DROP_REASONS)


def test_an_oversize_message_is_counted_where_it_arrives_and_never_sent_by_a_fewhug_process(tmp_path):
    """Over the bus limit: a stranger's (sent with congestion control BLOCK, so Zenoh delivers it) is counted
    as oversize by the receiver and dropped; one of our own processes does not send it and counts it."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = KeySpace("big")
    router = Bus(keys, zenoh_config("router", listen=endpoint))
    small = 1 << 20
    receiver = Bus(keys, zenoh_config("client", connect=endpoint), max_message_bytes=small)
    sender = Bus(keys, zenoh_config("client", connect=endpoint), max_message_bytes=small)
    try:
        got = []
        receiver.subscribe(keys.selector_control, lambda k, m: got.append(m))
        oversize = metrics.BUS_MALFORMED.labels("oversize")._value.get
        before = oversize()
        big = SelectorControl("weight", labeller_id="x" * (2 * small), weight=1.0)
        sender.publish(keys.selector_control, big, block=True)  # ours: refused before it leaves
        assert oversize() == before + 1
        stranger = sender.session  # the same bytes through plain Zenoh, as a stranger would
        from fewhug.bus.codec import encode

        assert wait_until(lambda: (stranger.put(keys.selector_control, encode(big),
                                                congestion_control=zenoh.CongestionControl.BLOCK),
                                   oversize() >= before + 2)[1], 60)
        assert got == []
    finally:
        for bus in (sender, receiver, router):
            bus.close()
