# Alert rules for FewHug runs (loaded by deploy/prometheus.yml; unit tests: deploy/alerts_test.yml,
# run by tests/test_prometheus_scrape.py with `promtool test rules`). Every series carries the labels
# the discovery file gives it: role, id (actor-0, synthetic-0, ...), run.
groups:
  - name: fewhug
    rules:
      - alert: FewhugProcessDown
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
