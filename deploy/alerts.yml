# Alert rules for FewHug runs (loaded by deploy/prometheus.yml; unit tests: deploy/alerts_test.yml,
# run by tests/test_prometheus_scrape.py with `promtool test rules`). Every series carries the labels
# the discovery file gives it: role, id (actor-0, synthetic-0, ...), run.
groups:
  - name: fewhug
    rules:
      - alert: FewhugProcessDown
        # fewhug run keeps every process it has seen as a target while the run lives (at its latest life's port):
        # one killed, or hung (SIGSTOP: its scrape times out), reads up == 0 rather than leaving the targets.
        # 1 minute lets the supervisor's restart of a crashed role go by (back in 5-30 s)
        expr: up{job="fewhug"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.role }} {{ $labels.id }} of run {{ $labels.run }} is down"

      - alert: FewhugHeartbeatStale
        # the process answers scrapes but its main loop stopped turning (stuck, or blocked on a dead peer)
        expr: time() - fewhug_heartbeat_timestamp_seconds > 60
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.role }} {{ $labels.id }} of run {{ $labels.run }}: main loop stalled"

      - alert: FewhugRoleRestarting
        # the supervisor restarted a role 3 times in 10 minutes (bus.restart_window_s); past bus.restart_limit
        # (5 by default) the run fails. Each restart alone goes by: FewhugProcessDown covers a role that stays down
        expr: increase(fewhug_supervisor_restarts_total{role="launcher"}[10m]) > 2
        labels: {severity: warning}
        annotations:
          summary: "run {{ $labels.run }}: {{ $labels.child }} restarted {{ $value | printf \"%.0f\" }} times in 10 minutes"

      - alert: FewhugRouterDown
        # the launcher's bus session lost the router (dead, or stalled: dropped after the 10 s session lease).
        # Every process is cut off from the others though each still answers its scrapes (up stays 1)
        expr: fewhug_bus_router_connected{role="launcher"} == 0
        for: 30s
        labels: {severity: critical}
        annotations:
          summary: "run {{ $labels.run }}: the bus router is gone (the launcher lost it)"

      - alert: FewhugActorWaiting
        # an actor that collects nothing because it waits: for the learner or the selector (gone or hung), or
        # for a person to reset its robot (waiting_for_reset)
        expr: fewhug_actor_state{role="actor", state=~"waiting.*"} == 1
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.id }} of run {{ $labels.run }} is {{ $labels.state }} for 2 minutes"

      - alert: FewhugNoEnvSteps
        # the learner took in nothing for 10 minutes: no actor collects, or none reaches it
        expr: increase(fewhug_env_steps_total{role="learner"}[10m]) == 0
        for: 1m
        labels: {severity: warning}
        annotations:
          summary: "run {{ $labels.run }}: no env steps reached the learner for 10 minutes"

      - alert: FewhugPolicyLagHigh
        # gradient steps between the learner's policy and the one an actor acts with (about 100 is normal)
        expr: fewhug_policy_lag_versions{role="actor"} > 2000
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.id }} of run {{ $labels.run }} acts with a policy {{ $value }} versions old"

      - alert: FewhugLearnerBacklogHigh
        # actors pause at bus.max_backlog_steps (300 by default): a backlog far above it means they do not
        expr: fewhug_learner_backlog_steps > 5000
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "run {{ $labels.run }}: the learner is {{ $value }} env steps behind"

      - alert: FewhugBreadcrumbFallbacksRising
        # more than a fifth of episodes start without a breadcrumb from the selector
        expr: |
          sum by (run) (rate(fewhug_breadcrumb_fallbacks_total{role="actor"}[5m]))
            / sum by (run) (rate(fewhug_episodes_total{role="actor"}[5m])) > 0.2
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "run {{ $labels.run }}: actors fall back on {{ $value | humanizePercentage }} of breadcrumbs"

      - alert: FewhugRecorderLosing
        expr: |
          increase(fewhug_recorder_lost_total[5m]) > 0
            or increase(fewhug_recorder_unrecovered_total[5m]) > 0
            or increase(fewhug_recorder_write_errors_total[5m]) > 0
        labels: {severity: critical}
        annotations:
          summary: "run {{ $labels.run }}: the recording is losing messages"

      - alert: FewhugDiskNearlyFull
        expr: fewhug_recorder_disk_free_bytes < 1e9
        for: 1m
        labels: {severity: warning}
        annotations:
          summary: "run {{ $labels.run }}: {{ $value | humanize1024 }}B left where the recording is written"

      - alert: FewhugNoLabelsWhileQuestionsWait
        # people are asked but nobody answers: the gateway's link was not shared, or everyone left
        expr: |
          fewhug_gateway_queue_depth > 0
            and on (run, id) sum by (run, id) (increase(fewhug_gateway_answers_total[15m])) == 0
        for: 1m
        labels: {severity: warning}
        annotations:
          summary: "run {{ $labels.run }}: {{ $value }} questions wait and no answer came for 15 minutes"

      - alert: FewhugSuccessCollapsed
        # the policy reached the target and then lost it (a corrupted selector, a robot that changed)
        expr: fewhug_success_rate{role="learner"} < 0.5 and max_over_time(fewhug_success_rate{role="learner"}[2h]) >= 0.9
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "run {{ $labels.run }}: success fell to {{ $value }} after reaching 0.9"
