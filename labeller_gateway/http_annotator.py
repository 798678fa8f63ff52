"""Synthetic annotators that use the gateway exactly as a browser does: join with the invite link,
take questions from the event stream, POST answers with an Idempotency-Key, and resend an
unacknowledged answer with the same key after a network error or a gateway restart.

``fewhug annotate`` runs N of them in one process (asyncio); the load benchmark uses the same class.
"""

from __future__ import annotations

import asyncio
import json
import time
import uuid
from dataclasses import dataclass, field

import httpx
import numpy as np
from httpx_sse import aconnect_sse

from fewhug.labeller_gateway.synthetic import SyntheticLabeller


@dataclass
class AnnotatorLog:
    """What one annotator saw: acknowledged answers (answer id -> key) and request latencies."""

    acked: dict[int, str] = field(default_factory=dict)
    label_acked: set[int] = field(default_factory=set)
    latencies_ms: list[float] = field(default_factory=list)
    sent_at: list[float] = field(default_factory=list)  # monotonic time of each answer POST
    rejected: dict[int, int] = field(default_factory=dict)
    retries: int = 0
    reconnects: int = 0
    reconnect_reasons: dict[str, int] = field(default_factory=dict)


class HttpAnnotator:
    def __init__(self, base_url: str, invite: str, name: str, labeller: SyntheticLabeller,
                 think_s: tuple[float, float] = (0.0, 0.0), rng: np.random.Generator | None = None,
                 fetch_images: bool = False):
        self.base_url = base_url.rstrip("/")
        self.invite = invite
        self.name = name
        self.labeller = labeller
        self.think_s = think_s
        self.rng = rng or np.random.default_rng()
        self.log = AnnotatorLog()
        self.headers: dict[str, str] = {}
        self.done: set[str] = set()  # lease ids answered (acknowledged or rejected)
        self.fetch_images = fetch_images  # load both pictures first, as a browser does (load tests)

    async def run(self, stop: asyncio.Event) -> AnnotatorLog:
        timeout = httpx.Timeout(10.0, read=30.0)
        async with httpx.AsyncClient(base_url=self.base_url, timeout=timeout) as client:
            while not stop.is_set():
                try:
                    if not self.headers:
                        await self._join(client)
                    await self._stream(client, stop)
                except (httpx.TransportError, httpx.HTTPStatusError) as e:
                    self.log.reconnects += 1
                    why = type(e).__name__ + (f" {e.response.status_code}" if isinstance(e, httpx.HTTPStatusError)
                                              else "")
                    self.log.reconnect_reasons[why] = self.log.reconnect_reasons.get(why, 0) + 1
                    limited = isinstance(e, httpx.HTTPStatusError) and e.response.status_code == 429
                    await _sleep_or_stop(stop, float(e.response.headers.get("Retry-After", 1)) if limited else 0.2)
        return self.log

    async def _join(self, client: httpx.AsyncClient) -> None:
        r = await client.post("/api/join", json={"invite": self.invite, "params": {"annotator": self.name}})
        r.raise_for_status()
        self.headers = {"Authorization": f"Bearer {r.json()['session']}"}

    async def _stream(self, client: httpx.AsyncClient, stop: asyncio.Event) -> None:
        async with aconnect_sse(client, "GET", "/api/events", headers=self.headers) as events:
            events.response.raise_for_status()
            stopper = asyncio.ensure_future(stop.wait())
            iterator = events.aiter_sse().__aiter__()
            try:
                while not stop.is_set():
                    nxt = asyncio.ensure_future(iterator.__anext__())
                    finished, _ = await asyncio.wait({nxt, stopper}, return_when=asyncio.FIRST_COMPLETED)
                    if nxt not in finished:
                        nxt.cancel()
                        return
                    sse = nxt.result()
                    if sse.event != "questions":
                        continue
                    for lease in json.loads(sse.data)["leases"]:
                        if lease["lease_id"] not in self.done and not stop.is_set():
                            await self._answer(client, lease, stop)
            except StopAsyncIteration:
                raise httpx.RemoteProtocolError("event stream ended") from None
            finally:
                stopper.cancel()

    async def _answer(self, client: httpx.AsyncClient, lease: dict, stop: asyncio.Event) -> None:
        lo, hi = self.think_s
        shown = time.monotonic()
        if self.fetch_images:
            for url in (lease["left_image"], lease["right_image"]):
                (await client.get(url, headers=self.headers)).raise_for_status()
        if hi > 0:
            await _sleep_or_stop(stop, float(self.rng.uniform(lo, hi)))
        answer = self.labeller.answer(np.asarray(lease["left_state"], np.float32),
                                      np.asarray(lease["right_state"], np.float32),
                                      np.asarray(lease["goal"], np.float32))
        body = {"question_id": lease["question_id"], "lease_id": lease["lease_id"],
                "answer": answer or "timeout", "client_latency_ms": (time.monotonic() - shown) * 1000}
        key = uuid.uuid4().hex
        while True:  # the same key until the gateway gives a definite answer
            start = time.perf_counter()
            try:
                r = await client.post("/api/answers", json=body, headers={**self.headers, "Idempotency-Key": key})
            except httpx.TransportError:
                self.log.retries += 1
                await asyncio.sleep(0.2)
                continue
            if r.status_code == 429 or r.status_code >= 500:
                self.log.retries += 1
                await asyncio.sleep(0.2)
                continue
            break
        if not stop.is_set():  # steady state only: the test's own shutdown is not the gateway's latency
            self.log.latencies_ms.append((time.perf_counter() - start) * 1000)
            self.log.sent_at.append(time.monotonic())
        self.done.add(lease["lease_id"])
        if r.status_code == 401:  # the session is gone (a new database): join again
            self.headers = {}
            raise httpx.HTTPStatusError("session lost", request=r.request, response=r)
        if r.is_success:
            reply = r.json()
            self.log.acked[reply["answer_id"]] = key
            if body["answer"] != "timeout":
                self.log.label_acked.add(reply["answer_id"])
        else:
            self.log.rejected[r.status_code] = self.log.rejected.get(r.status_code, 0) + 1


async def _sleep_or_stop(stop: asyncio.Event, seconds: float) -> None:
    try:
        await asyncio.wait_for(stop.wait(), timeout=seconds)
    except TimeoutError:
        pass


async def run_annotators(annotators: list[HttpAnnotator], stop: asyncio.Event) -> list[AnnotatorLog]:
    return await asyncio.gather(*(a.run(stop) for a in annotators))


def gateway_address(out, timeout_s: float = 60.0) -> tuple[str, str]:
    """(URL, invite token) from OUT/gateway.json, waiting for the gateway to write it."""
    from pathlib import Path

    path = Path(out) / "gateway.json"
    end = time.monotonic() + timeout_s
    while not path.exists():
        if time.monotonic() > end:
            raise RuntimeError(f"no {path} after {timeout_s:.0f} s: is the gateway running?")
        time.sleep(0.1)
    info = json.loads(path.read_text())
    return info["url"], info["invite"]


def annotate_until_stopped(cfg, url: str | None, invite: str | None, count: int, think_s: tuple[float, float],
                           stop_event) -> list[AnnotatorLog]:
    """``fewhug annotate``: ``count`` synthetic annotators of profile ``cfg.labeller`` until stopped."""
    import threading
    import zlib

    from fewhug.builder import env_info, make_env

    if url is None or invite is None:
        found_url, found_invite = gateway_address(cfg.out)
        url, invite = url or found_url, invite or found_invite
    env = make_env(cfg)
    wrong_goal = env_info(env, cfg.seed).start
    annotators = []
    for i in range(count):
        name = f"synthetic-{cfg.labeller}-{i}"
        rng = np.random.default_rng(zlib.crc32(name.encode()) + cfg.seed)
        labeller = SyntheticLabeller(cfg.labeller, cfg.labeller_params, env.unwrapped.oracle_distance, rng,
                                     default_wrong_goal=wrong_goal, labeller_id=name)
        annotators.append(HttpAnnotator(url, invite, name, labeller, think_s, rng))

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        threading.Thread(target=lambda: (stop_event.wait(), loop.call_soon_threadsafe(stop.set)), daemon=True).start()
        return await run_annotators(annotators, stop)

    return asyncio.run(main())
