"""``fewhug labeller``: a synthetic labeller on the bus.

Answers label requests with a SyntheticLabeller profile and publishes each answer,
sequence-numbered, under its own labeller id. Many can run at once and join or
leave at any time; the selector never waits for them. The web gateway publishes
the same LabelAnswer messages on the same keys (for its annotators: see the package's docstring).
"""

from __future__ import annotations

import collections
import threading
import time
import zlib

import numpy as np

from fewhug.bus.codec import LabelAnswer, LabelRequest
from fewhug.config import TrainConfig
from fewhug.labeller_gateway.synthetic import SyntheticLabeller
from fewhug.node import Node


class LabellerNode(Node):
    """A synthetic labeller's process: answers every label request it hears, in the order heard, with its
    profile's answer, on ``labels/answer/<id>`` as ``<id>@<incarnation>`` (its seqs start at 0 each life)."""

    role = "labeller"

    def __init__(self, cfg: TrainConfig, labeller_id: str, stop_event: threading.Event | None = None,
                 max_answers: int | None = None):
        from fewhug.builder import env_info, make_env
        from fewhug.bus.spec import run_spec

        env = make_env(cfg)
        info = env_info(env, cfg.seed)
        oracle = env.unwrapped.oracle_distance  # type: ignore[attr-defined]  # every GoalEnv has one
        self.labeller = SyntheticLabeller(cfg.labeller, cfg.labeller_params, oracle,
                                          np.random.default_rng(zlib.crc32(labeller_id.encode())),
                                          default_wrong_goal=info.start, labeller_id=labeller_id)
        super().__init__(cfg, labeller_id, spec=run_spec(cfg, info, weights=False), stop_event=stop_event)
        self.max_answers = max_answers
        """Stop after this many answers (None: until stopped)."""
        self.requests: collections.deque[LabelRequest] = collections.deque()
        """Label requests heard and not answered yet, the oldest first."""
        self.seq = 0
        """Answers published so far (the next answer's sequence number)."""
        self.listen("label_requests", lambda key, req: self.requests.append(req))
        self.answers = self.reliable_publisher("label_answers", labeller=labeller_id)

    def tick(self) -> bool | None:
        if self.max_answers is not None and self.seq >= self.max_answers:
            return False
        if not self.requests:
            time.sleep(0.005)
            return None
        self.answer(self.requests.popleft())
        return None

    def answer(self, req: LabelRequest) -> None:
        """Answer one request (a is shown on the left); a silent labeller's unanswered one is dropped."""
        answer = self.labeller.answer(req.state_a, req.state_b, req.goal)
        if answer is None:
            return
        self.answers.publish(LabelAnswer(
            question_id=req.question_id, labeller_id=self.ident, seq=self.seq, answer=answer, left_is_a=True,
            goal=req.goal, state_a=req.state_a, state_b=req.state_b, sender=self.sender))
        self.seq += 1

    def finish(self) -> int:
        return self.seq


def run_labeller(cfg: TrainConfig, labeller_id: str, stop_event: threading.Event | None = None,
                 max_answers: int | None = None) -> int:
    """Answer until stopped (or ``max_answers``); returns how many answers were published."""
    return LabellerNode(cfg, labeller_id, stop_event, max_answers).run()
