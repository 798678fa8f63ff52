"""``fewhug labeller``: a synthetic annotator on the bus.

Answers label requests with a SyntheticLabeller profile and publishes each answer,
sequence-numbered, under its own labeller id. Many can run at once and join or
leave at any time; the selector never waits for them. The web gateway publishes
the same LabelAnswer messages on the same keys.
"""

from __future__ import annotations

import collections
import threading
import time
import zlib

import numpy as np
from fewhug.labeller_gateway.synthetic import SyntheticLabeller

from fewhug.bus.codec import LabelAnswer, LabelRequest
from fewhug.bus.keys import incarnation
from fewhug.config import TrainConfig
from fewhug.service import Service


def run_labeller(cfg: TrainConfig, labeller_id: str, stop_event: threading.Event | None = None,
                 max_answers: int | None = None) -> int:
    """Answer until stopped (or ``max_answers``); returns how many answers were published."""
    from fewhug.builder import env_info, make_env, run_spec

    env = make_env(cfg)
    labeller = SyntheticLabeller(cfg.labeller, cfg.labeller_params, env.unwrapped.oracle_distance,
                                 np.random.default_rng(zlib.crc32(labeller_id.encode())),
                                 default_wrong_goal=env_info(env, cfg.seed).start, labeller_id=labeller_id)
    requests: collections.deque[LabelRequest] = collections.deque()
    service = Service(cfg, "labeller", labeller_id, spec=run_spec(cfg, env_info(env, cfg.seed)),
                      stop_event=stop_event)
    bus, keys = service.bus, service.keys
    bus.subscribe(keys.all_label_requests, lambda key, msg: requests.append(msg) if isinstance(msg, LabelRequest)
                  else None)
    service.announce()
    answers = bus.reliable_publisher(keys.label_answer(labeller_id))
    sender = incarnation(labeller_id)  # this life's: its seqs start at 0 again
    seq = 0
    try:
        while service.running() and (max_answers is None or seq < max_answers):
            if not requests:
                time.sleep(0.005)
                continue
            req = requests.popleft()
            answer = labeller.answer(req.state_a, req.state_b, req.goal)  # a is shown on the left
            if answer is None:
                continue  # silent: the question goes unanswered
            answers.publish(LabelAnswer(
                question_id=req.question_id, labeller_id=labeller_id, seq=seq, answer=answer, left_is_a=True,
                goal=req.goal, state_a=req.state_a, state_b=req.state_b, sender=sender))
            seq += 1
        return seq
    finally:
        service.close()
