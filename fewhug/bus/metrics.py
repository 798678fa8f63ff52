"""Prometheus metrics of FewHug's processes (names shared with deploy/ dashboards and alerts).

Naming: ``fewhug_<subsystem>_<name>_<unit>``; counters end in ``_total``. Every metric is made
unregistered: each process serves only its role's (``serve_metrics(role)``: the bus counters and
the heartbeat, plus ``BY_ROLE[role]``), so a learner's success rate is not also exported as 0 by
every actor. Processes are told apart by the labels Prometheus adds from the discovery file
(``role``, ``id``, ``run``; see ``Launcher.write_scrape_targets``). Labelled metrics whose label
values are known up front start at 0 (``_known_labels``) so a panel shows 0, not "No data".
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, start_http_server

from fewhug.bus.codec import ACTOR_STATES


def _counter(name: str, doc: str, labels=(), **kw) -> Counter:
    return Counter(name, doc, labels, registry=None, **kw)


def _gauge(name: str, doc: str, labels=(), **kw) -> Gauge:
    return Gauge(name, doc, labels, registry=None, **kw)


def _histogram(name: str, doc: str, labels=(), **kw) -> Histogram:
    return Histogram(name, doc, labels, registry=None, **kw)


BUS_MESSAGES_IN = _counter("fewhug_bus_messages_in_total", "Bus messages received", ["type"])
BUS_MESSAGES_OUT = _counter("fewhug_bus_messages_out_total", "Bus messages sent", ["type"])
BUS_BYTES_IN = _counter("fewhug_bus_in_bytes_total", "Bus payload bytes received")
BUS_BYTES_OUT = _counter("fewhug_bus_out_bytes_total", "Bus payload bytes sent")
BUS_MALFORMED = _counter("fewhug_bus_malformed_dropped_total", "Malformed bus messages dropped", ["reason"])
BUS_DUPLICATES = _counter("fewhug_bus_duplicates_dropped_total", "Duplicate sequence-numbered messages dropped",
                         ["type"])

ENV_STEPS = _counter("fewhug_env_steps_total", "Training env steps collected (or received, for the learner)")
EPISODES = _counter("fewhug_episodes_total", "Episodes collected (or received)")
STEPS_PER_SECOND = _gauge("fewhug_env_steps_per_second", "Env steps per second over the last window")
TRAIN_SAMPLES_PER_SECOND = _gauge("fewhug_train_samples_per_second", "Relabelled gradient samples per second")
SUCCESS_RATE = _gauge("fewhug_success_rate", "Last evaluation's success rate (fraction)")
POLICY_VERSION = _gauge("fewhug_policy_version", "Policy version held by this process")
POLICY_LAG = _gauge("fewhug_policy_lag_versions", "Learner's policy version minus the version this actor used")
SELECTOR_VERSION = _gauge("fewhug_selector_version", "Selector version in use")
LABELS_RECEIVED = _counter("fewhug_labels_received_total", "Label answers received", ["labeller"])
LABELS_USED = _gauge("fewhug_labels_used", "Answered comparisons in the selector's buffer (don't know included)")
BREADCRUMB_LATENCY = _histogram("fewhug_breadcrumb_latency_seconds", "Breadcrumb request round trip",
                               buckets=(1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5,
                                        1.0))
BREADCRUMB_WAIT = _histogram("fewhug_breadcrumb_wait_seconds",
                             "Time an actor's envs waited for their breadcrumbs (asked during the episode before)",
                             buckets=(1e-5, 1e-4, 1e-3, 1e-2, 0.1, 0.5, 1.0))
BREADCRUMB_FALLBACKS = _counter("fewhug_breadcrumb_fallbacks_total", "Breadcrumb requests that fell back", ["why"])
GATEWAY_REQUESTS = _counter("fewhug_gateway_requests_total", "Gateway HTTP requests", ["route", "status"])
GATEWAY_LATENCY = _histogram("fewhug_gateway_request_seconds", "Gateway HTTP request handling time", ["route"],
                            buckets=(1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5))
GATEWAY_ANSWERS = _counter("fewhug_gateway_answers_total", "Answers committed by the gateway", ["answer"])
GATEWAY_LATE = _counter("fewhug_gateway_late_answers_total", "Answers committed after the countdown (in the grace)")
GATEWAY_REJECTED = _counter("fewhug_gateway_rejected_answers_total", "Answers refused, by HTTP status", ["status"])
GATEWAY_QUEUE = _gauge("fewhug_gateway_queue_depth", "Questions waiting for an annotator")
GATEWAY_OUTBOX = _gauge("fewhug_gateway_outbox_pending", "Committed answers not yet published to the bus")
GATEWAY_ANNOTATORS = _gauge("fewhug_gateway_active_annotators", "Annotators who answered in the last 2 minutes")
# "of_role", not "role": Prometheus's target label "role" (the exporting process's) would clash
ACTOR_CONTROL_HZ = _gauge("fewhug_actor_control_rate_hz", "Steps per second an actor's env achieves within episodes")
ACTOR_TARGET_HZ = _gauge("fewhug_actor_control_target_hz", "The control rate the actor's env declares (0: none)")
ACTOR_LATE_STEPS = _counter("fewhug_actor_late_steps_total", "Steps more than 5 % after their tick")
ACTOR_STATE = _gauge("fewhug_actor_state", "1 for the actor's state (running, paused, estopped, waiting_for_reset, "
                     "waiting_for_learner, ...: fewhug.bus.codec.ACTOR_STATES)", ["state"])
ALIVE = _gauge("fewhug_alive_processes", "Processes alive on the bus, by role", ["of_role"])
RESTARTS = _counter("fewhug_supervisor_restarts_total", "Roles restarted by the fewhug run supervisor", ["child"])
HEARTBEAT = _gauge("fewhug_heartbeat_timestamp_seconds", "Unix time of this process's last loop iteration")
ROUTER_CONNECTED = _gauge("fewhug_bus_router_connected",
                         "1 while this process's bus session is linked to the router (the launcher's: 0 when the "
                         "router is gone or stalled, seen after the session lease)")
LEARNER_BACKLOG = _gauge("fewhug_learner_backlog_steps", "Env steps the learner received and has not trained on yet")
MEAN_POLICY_LAG = _gauge("fewhug_learner_mean_policy_lag_versions",
                         "Mean policy version lag of the last 200 trajectories taken in")
REPLAY_RATIO = _gauge("fewhug_learner_replay_ratio", "Relabelled gradient samples per env step (policy.replay_ratio)")
REPLAY_RATIO_MET = _gauge("fewhug_learner_replay_ratio_met", "Gradient samples trained per env step taken in, so far")
LEARNER_SKIPPED_SAMPLES = _counter("fewhug_learner_skipped_samples_total",
                                   "Replay-ratio samples given up by decoupled collection (the learner was behind)")
# what a learner refused or could not read (fewhug.checkpoint, LearnerLoop); the launcher says it on its stderr
CHECKPOINTS_REFUSED = _counter("fewhug_learner_checkpoints_refused_total",
                               "Checkpoints refused at resume (digest, format, not finite, not this run's)",
                               ["file", "reason"])
RESUME_SOURCES = ("checkpoint", "previous", "recording")
"""What a resumed learner's policy came from: OUT/checkpoint.pt, checkpoint.prev.pt, or none (the recording alone)."""
RESUMED_FROM = _gauge("fewhug_learner_resumed_from", "1 for what a resumed learner's policy came from: checkpoint, "
                      "previous (checkpoint.prev.pt) or recording (no good checkpoint: a fresh policy)", ["source"])
RESUME_UNREAD_TRAJECTORIES = _counter("fewhug_learner_resume_unread_trajectories_total",
                                      "Trajectories a resume could not read from the recording (at least)")
RESUME_UNREAD_ENV_STEPS = _counter("fewhug_learner_resume_unread_env_steps_total",
                                   "Env steps of those trajectories (at least; 0 when unknown)")
RESUME_DAMAGED_CHUNKS = _counter("fewhug_learner_resume_damaged_chunks_total",
                                 "Recording chunks a resume skipped (checksum or decompression failed)")
RESUME_FILES_CUT_SHORT = _counter("fewhug_learner_resume_files_cut_short_total",
                                  "Recording files a resume could not read to their end (cut, torn or damaged)")
NONFINITE_REFUSED = _counter("fewhug_learner_nonfinite_refused_total",
                             "Training slices whose weights or optimiser state came out not finite: undone "
                             "(the last good state put back, never published)")
RECORDED = _counter("fewhug_recorder_messages_total", "Messages written to MCAP")
RECORDED_BYTES = _counter("fewhug_recorder_bytes_total", "Payload bytes written to MCAP")
RECORDER_LOST = _counter("fewhug_recorder_lost_total", "Messages dropped because the ring was full")
RECORDER_UNRECOVERED = _counter("fewhug_recorder_unrecovered_total", "Trajectories or answers published while the "
                                "recorder was away that no publisher still had")
RECORDER_SKIPPED_WEIGHTS = _counter("fewhug_recorder_weights_skipped_total",
                                    "Policy weight messages not recorded (decimated)")
RECORDER_WRITE_ERRORS = _counter("fewhug_recorder_write_errors_total",
                                 "Failed writes to the recording (full disk, read-only folder)")
RECORDER_DISK_FREE = _gauge("fewhug_recorder_disk_free_bytes", "Free bytes where the recording is written")

COMMON = (BUS_MESSAGES_IN, BUS_MESSAGES_OUT, BUS_BYTES_IN, BUS_BYTES_OUT, BUS_MALFORMED, BUS_DUPLICATES, HEARTBEAT)
BY_ROLE = {
    "learner": (ENV_STEPS, EPISODES, STEPS_PER_SECOND, TRAIN_SAMPLES_PER_SECOND, SUCCESS_RATE, POLICY_VERSION,
                LEARNER_BACKLOG, MEAN_POLICY_LAG, REPLAY_RATIO, REPLAY_RATIO_MET, LEARNER_SKIPPED_SAMPLES,
                CHECKPOINTS_REFUSED, RESUMED_FROM, RESUME_UNREAD_TRAJECTORIES, RESUME_UNREAD_ENV_STEPS,
                RESUME_DAMAGED_CHUNKS, RESUME_FILES_CUT_SHORT, NONFINITE_REFUSED),
    "actor": (ENV_STEPS, EPISODES, POLICY_VERSION, POLICY_LAG, SELECTOR_VERSION, BREADCRUMB_LATENCY, BREADCRUMB_WAIT,
              BREADCRUMB_FALLBACKS, ACTOR_CONTROL_HZ, ACTOR_TARGET_HZ, ACTOR_LATE_STEPS, ACTOR_STATE),
    "selector": (SELECTOR_VERSION, LABELS_RECEIVED, LABELS_USED, ALIVE),
    "labeller": (),
    "gateway": (GATEWAY_REQUESTS, GATEWAY_LATENCY, GATEWAY_ANSWERS, GATEWAY_LATE, GATEWAY_REJECTED, GATEWAY_QUEUE,
                GATEWAY_OUTBOX, GATEWAY_ANNOTATORS),
    "recorder": (RECORDED, RECORDED_BYTES, RECORDER_LOST, RECORDER_UNRECOVERED, RECORDER_SKIPPED_WEIGHTS,
                 RECORDER_WRITE_ERRORS, RECORDER_DISK_FREE),
    "launcher": (RESTARTS, ROUTER_CONNECTED),
}


DROP_REASONS = ("malformed", "bad_envelope", "unknown_type", "wrong_version", "bad_body", "bad_array",
                "bad_extension", "oversize",  # the codec's (fewhug.bus.codec)
                "wrong_type",  # a message of another type than its key's (KeySpace.message_type)
                "wrong_sender",  # a message naming a sender whose key it is not on (KeySpace.wrong_sender)
                "bad_shape", "bad_dtype", "not_finite", "out_of_range", "too_large",
                "bad_string")  # the run's (fewhug.bus.spec)
"""Why a bus message is dropped: the ``reason`` label of ``fewhug_bus_malformed_dropped_total``."""


def _known_labels() -> None:
    for why in ("last_good", "true_goal"):
        BREADCRUMB_FALLBACKS.labels(why)
    for kind in ("trajectory", "label_answer"):
        BUS_DUPLICATES.labels(kind)
    for answer in ("left", "right", "dont_know"):
        GATEWAY_ANSWERS.labels(answer)
    for state in ACTOR_STATES:
        ACTOR_STATE.labels(state)
    for reason in DROP_REASONS:
        BUS_MALFORMED.labels(reason)
    for source in RESUME_SOURCES:
        RESUMED_FROM.labels(source)
    for status in ("403", "404", "409", "410", "422"):  # labeller_gateway.store.AnswerRejected's
        GATEWAY_REJECTED.labels(status)


_known_labels()


def registry_for(role: str) -> CollectorRegistry:
    """The metrics a process of ``role`` serves (unknown roles: the common ones)."""
    registry = CollectorRegistry(auto_describe=True)
    for metric in dict.fromkeys(COMMON + BY_ROLE.get(role, ())):
        registry.register(metric)
    ProcessCollector(registry=registry)  # the process's CPU, memory and open files
    return registry


def serve_metrics(role: str, port: int = 0, addr: str = "127.0.0.1") -> int:
    """Start the /metrics HTTP server of a ``role`` process; port 0 picks a free port. Returns the port."""
    server, _thread = start_http_server(port, addr=addr, registry=registry_for(role))
    return server.server_port
