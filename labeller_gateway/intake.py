"""Label requests in, stored questions out; each state is drawn once, with the goal, as a JPEG.

Pictures are not stored: they are drawn again from the stored states whenever they are not in
the in-memory cache (after a restart), so the database only holds what cannot be redone.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict

import cv2
import numpy as np

from fewhug import envs
from fewhug.bus.codec import LabelRequest
from fewhug.labeller_gateway.store import LabelStore

JPEG_QUALITY = 90
CACHED_IMAGES = 4000


def encode_jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


class QuestionIntake:
    """Renders and stores questions; optionally adds gold copies whose answer the env's oracle knows."""

    def __init__(self, store: LabelStore, image_px: int = 256, gold_fraction: float = 0.0,
                 rng: np.random.Generator | None = None):
        self.store = store
        self.image_px = image_px
        self.gold_fraction = gold_fraction
        self.rng = rng or np.random.default_rng()
        self._envs: dict[str, object] = {}
        self._images: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._lock = threading.Lock()

    def task(self, env: str, env_kwargs: dict):
        """The env's task object (renderer, oracle), built once per (env, kwargs)."""
        key = env + json.dumps(env_kwargs, sort_keys=True)
        if key not in self._envs:
            self._envs[key] = envs.make(env, **env_kwargs).unwrapped
        return self._envs[key]

    def _draw(self, env: str, env_kwargs: dict, state, goal) -> bytes:
        return encode_jpeg(self.task(env, env_kwargs).render_state(state, goal, self.image_px))

    def _cache(self, key: tuple[str, str], jpeg: bytes) -> None:
        with self._lock:
            self._images[key] = jpeg
            self._images.move_to_end(key)
            while len(self._images) > CACHED_IMAGES:
                self._images.popitem(last=False)

    def cached_image(self, question_id: str, which: str) -> bytes | None:
        """The JPEG if it is in memory (no database read, no drawing), else None."""
        with self._lock:
            return self._images.get((question_id, which))

    def image(self, question_id: str, which: str) -> bytes | None:
        """The JPEG of state ``which`` ('a' or 'b') of a question with its goal; None if unknown."""
        with self._lock:
            jpeg = self._images.get((question_id, which))
        if jpeg is None:
            q = self.store.question(question_id)
            if q is None:
                return None
            jpeg = self._draw(q["env"], q["env_kwargs"], q[f"state_{which}"], q["goal"])
            self._cache((question_id, which), jpeg)
        return jpeg

    def add(self, req: LabelRequest) -> bool:
        """Store one request (False if it was already stored: a resend)."""
        return self.add_many([req]) == 1

    def add_many(self, requests: list[LabelRequest]) -> int:
        """Draw and store requests in one commit (gold copies included); returns how many were new."""
        questions = []
        for req in requests:
            task = self.task(req.env, req.env_kwargs)
            q = {"question_id": req.question_id, "env": req.env, "env_kwargs": req.env_kwargs,
                 "selector_version": req.selector_version, "goal": req.goal, "state_a": req.state_a,
                 "state_b": req.state_b}
            questions.append(q)
            images = {w: self._draw(req.env, req.env_kwargs, q[f"state_{w}"], req.goal) for w in "ab"}
            if self.gold_fraction > 0 and self.rng.random() < self.gold_fraction:
                d = task.oracle_distance(np.stack([req.state_a, req.state_b]), np.stack([req.goal, req.goal]))
                if abs(float(d[0]) - float(d[1])) > 1e-6:  # a tie has no gold answer
                    questions.append({**q, "question_id": f"gold-{req.question_id}", "from_selector": False,
                                      "gold": "a" if d[0] < d[1] else "b"})
                    for w, jpeg in images.items():
                        self._cache((f"gold-{req.question_id}", w), jpeg)
            for w, jpeg in images.items():
                self._cache((req.question_id, w), jpeg)
        n_gold = sum(1 for q in questions if not q.get("from_selector", True))
        return self.store.add_questions(questions) - n_gold if questions else 0
