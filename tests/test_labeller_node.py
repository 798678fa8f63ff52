"""The bus labeller (``LabellerNode``): answers what it hears, in order, under its own id and incarnation."""

import threading

import numpy as np
from helpers import free_endpoint, subscribed, wait_until

from fewhug.bus import metrics
from fewhug.bus.codec import AuditEntry, LabelRequest
from fewhug.bus.session import bus_from_config
from fewhug.cli import parse_train_args


def test_the_bus_labeller_answers_each_request_once_in_order_and_drops_what_is_not_one(tmp_path):
    from fewhug.labeller_gateway.bus_labeller import LabellerNode

    endpoint = free_endpoint()
    cfg = parse_train_args(["--env", "four_rooms", "--bus.connect", endpoint, "--bus.run-id", "lab",
                            "--labeller", "perfect", "--out", str(tmp_path)])
    router = bus_from_config(cfg.bus, mode="router", listen=endpoint)
    client = bus_from_config(cfg.bus)
    node = LabellerNode(cfg, "lab-x", max_answers=3)
    returned: list = []
    thread = threading.Thread(target=lambda: returned.append(node.run()), daemon=True)
    answers: list = []
    try:
        client.subscribe(client.keys.all_label_answers, lambda key, msg: answers.append((key, msg)), reliable=True)
        thread.start()
        assert subscribed(client, client.keys.label_request("q0"))
        wrong_type = metrics.BUS_MALFORMED.labels("wrong_type")._value.get()
        client.publish(client.keys.label_request("q-bad"), AuditEntry("pin", "op@host", 1.0, "v1"), block=True)
        assert wait_until(lambda: metrics.BUS_MALFORMED.labels("wrong_type")._value.get() > wrong_type, 60)
        goal, far = np.array([0.3, 0.3], np.float32), np.array([-0.3, -0.3], np.float32)
        for i in range(3):  # the closer state on the left, then on the right
            a, b = (goal, far) if i % 2 == 0 else (far, goal)
            client.publish(client.keys.label_request(f"q{i}"), LabelRequest(f"q{i}", "four_rooms", goal, a, b, 0),
                           block=True)
        thread.join(timeout=120)
        assert not thread.is_alive() and returned == [3]  # max_answers reached: the node ended its loop
        assert wait_until(lambda: len(answers) == 3, 60)
        keys = {key for key, _ in answers}
        assert keys == {client.keys.label_answer("lab-x")}
        msgs = sorted((m for _, m in answers), key=lambda m: m.seq)
        assert [(m.question_id, m.seq, m.answer) for m in msgs] == [("q0", 0, "left"), ("q1", 1, "right"),
                                                                      ("q2", 2, "left")]
        assert {m.labeller_id for m in msgs} == {"lab-x"}
        assert {m.sender for m in msgs} == {node.sender} and node.sender.startswith("lab-x@")
    finally:
        node.stop_event.set()
        thread.join(timeout=30)
        client.close()
        router.close()
