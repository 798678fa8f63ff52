"""Prometheus metrics every FewHug process exposes (names shared with deploy/ dashboards).

Naming: ``fewhug_<subsystem>_<name>_<unit>``; counters end in ``_total``. Each
process serves them on 127.0.0.1 (``serve_metrics``) and advertises the port in
its liveliness token.
"""

from __future__ import annotations

from prometheus_client import Counter, Gauge, Histogram, start_http_server

BUS_MESSAGES_IN = Counter("fewhug_bus_messages_in_total", "Bus messages received", ["type"])
BUS_MESSAGES_OUT = Counter("fewhug_bus_messages_out_total", "Bus messages sent", ["type"])
BUS_BYTES_IN = Counter("fewhug_bus_in_bytes_total", "Bus payload bytes received")
BUS_BYTES_OUT = Counter("fewhug_bus_out_bytes_total", "Bus payload bytes sent")
BUS_MALFORMED = Counter("fewhug_bus_malformed_dropped_total", "Malformed bus messages dropped", ["reason"])
BUS_DUPLICATES = Counter("fewhug_bus_duplicates_dropped_total", "Duplicate sequence-numbered messages dropped",
                         ["type"])

ENV_STEPS = Counter("fewhug_env_steps_total", "Training env steps collected (or received, for the learner)")
EPISODES = Counter("fewhug_episodes_total", "Episodes collected (or received)")
STEPS_PER_SECOND = Gauge("fewhug_env_steps_per_second", "Env steps per second over the last window")
TRAIN_SAMPLES_PER_SECOND = Gauge("fewhug_train_samples_per_second", "Relabelled gradient samples per second")
SUCCESS_RATE = Gauge("fewhug_success_rate", "Last evaluation's success rate (fraction)")
POLICY_VERSION = Gauge("fewhug_policy_version", "Policy version held by this process")
POLICY_LAG = Gauge("fewhug_policy_lag_versions", "Learner's policy version minus the version this actor used")
SELECTOR_VERSION = Gauge("fewhug_selector_version", "Selector version in use")
LABELS_RECEIVED = Counter("fewhug_labels_received_total", "Label answers received", ["labeller"])
LABELS_USED = Gauge("fewhug_labels_used", "Answered comparisons in the selector's buffer (don't know included)")
BREADCRUMB_LATENCY = Histogram("fewhug_breadcrumb_latency_seconds", "Breadcrumb request round trip",
                               buckets=(1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5,
                                        1.0))
BREADCRUMB_FALLBACKS = Counter("fewhug_breadcrumb_fallbacks_total", "Breadcrumb requests that fell back", ["why"])
GATEWAY_REQUESTS = Counter("fewhug_gateway_requests_total", "Gateway HTTP requests", ["route", "status"])
GATEWAY_LATENCY = Histogram("fewhug_gateway_request_seconds", "Gateway HTTP request handling time", ["route"],
                            buckets=(1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5))
GATEWAY_ANSWERS = Counter("fewhug_gateway_answers_total", "Answers committed by the gateway", ["answer"])
GATEWAY_LATE = Counter("fewhug_gateway_late_answers_total", "Answers committed after the countdown (in the grace)")
GATEWAY_REJECTED = Counter("fewhug_gateway_rejected_answers_total", "Answers refused, by HTTP status", ["status"])
GATEWAY_QUEUE = Gauge("fewhug_gateway_queue_depth", "Questions waiting for an annotator")
GATEWAY_OUTBOX = Gauge("fewhug_gateway_outbox_pending", "Committed answers not yet published to the bus")
GATEWAY_ANNOTATORS = Gauge("fewhug_gateway_active_annotators", "Annotators who answered in the last 2 minutes")
ALIVE = Gauge("fewhug_alive_processes", "Processes alive on the bus, by role", ["role"])
RESTARTS = Counter("fewhug_supervisor_restarts_total", "Roles restarted by the fewhug run supervisor", ["child"])
HEARTBEAT = Gauge("fewhug_heartbeat_timestamp_seconds", "Unix time of this process's last loop iteration")


def serve_metrics(port: int = 0, addr: str = "127.0.0.1") -> int:
    """Start the /metrics HTTP server; port 0 picks a free port. Returns the port."""
    server, _thread = start_http_server(port, addr=addr)
    return server.server_port
