# Unit tests of deploy/alerts.yml:  promtool test rules deploy/alerts_test.yml
# Each alert fires on the series that should raise it, and not on its neighbours.
rule_files: [alerts.yml]
evaluation_interval: 10s
tests:
  - interval: 1m
    input_series:
      - series: 'up{job="fewhug", role="actor", id="actor-0", run="r"}'
        values: '1 1 0 0 0 0'
      - series: 'up{job="fewhug", role="actor", id="actor-1", run="r"}'
        values: '1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 4m
        alertname: FewhugProcessDown
        exp_alerts:
          - exp_labels: {job: fewhug, role: actor, id: actor-0, run: r, severity: critical}
            exp_annotations: {summary: "actor actor-0 of run r is down"}

  - interval: 1m
    input_series:
      - series: 'fewhug_heartbeat_timestamp_seconds{job="fewhug", role="learner", id="learner", run="r"}'
        values: '0 60 120 120 120 120 120'
      - series: 'fewhug_heartbeat_timestamp_seconds{job="fewhug", role="selector", id="selector", run="r"}'
        values: '0 60 120 180 240 300 360'
    alert_rule_test:
      - eval_time: 6m
        alertname: FewhugHeartbeatStale
        exp_alerts:
          - exp_labels: {job: fewhug, role: learner, id: learner, run: r, severity: critical}
            exp_annotations: {summary: "learner learner of run r: main loop stalled"}

  - interval: 15s
    # a restart within the minute (down for 45 s, then back at a new port) goes by
    input_series:
      - series: 'up{job="fewhug", role="labeller", id="synthetic-0", run="r", instance="127.0.0.1:4001"}'
        values: '1 1 0 0 0 0 stale'
      - series: 'up{job="fewhug", role="labeller", id="synthetic-0", run="r", instance="127.0.0.1:4002"}'
        values: '_ _ _ _ _ _ 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 1m15s
        alertname: FewhugProcessDown
        exp_alerts: []
      - eval_time: 2m45s
        alertname: FewhugProcessDown
        exp_alerts: []

  - interval: 1m
    # a healthy run: every process beats (the launcher too), nothing fires for half an hour
    input_series:
      - series: 'fewhug_heartbeat_timestamp_seconds{job="fewhug", role="launcher", id="run-1", run="r"}'
        values: '0+60x30'
      - series: 'fewhug_heartbeat_timestamp_seconds{job="fewhug", role="actor", id="actor-0", run="r"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 30m
        alertname: FewhugHeartbeatStale
        exp_alerts: []

  - interval: 1m
    input_series:
      - series: 'fewhug_supervisor_restarts_total{job="fewhug", role="launcher", id="run-1", run="r", child="actor-0"}'
        values: '0 0 1 1 2 2 3 3 3 3'
      - series: 'fewhug_supervisor_restarts_total{job="fewhug", role="launcher", id="run-1", run="r", child="learner"}'
        values: '0 0 1 1 2 2 2 2 2 2'
    alert_rule_test:
      - eval_time: 5m
        alertname: FewhugRoleRestarting
        exp_alerts: []
      - eval_time: 8m
        alertname: FewhugRoleRestarting
        exp_alerts:
          - exp_labels: {job: fewhug, role: launcher, id: run-1, run: r, child: actor-0, severity: warning}
            exp_annotations: {summary: "run r: actor-0 restarted 3 times in 10 minutes"}

  - interval: 10s
    input_series:
      - series: 'fewhug_bus_router_connected{job="fewhug", role="launcher", id="run-1", run="r"}'
        values: '1 1 1 0 0 0 0 0 1 1'
      - series: 'fewhug_bus_router_connected{job="fewhug", role="launcher", id="run-2", run="ok"}'
        values: '1 1 1 0 0 0 1 1 1 1'
    alert_rule_test:
      - eval_time: 50s
        alertname: FewhugRouterDown
        exp_alerts: []
      - eval_time: 1m10s
        alertname: FewhugRouterDown
        exp_alerts:
          - exp_labels: {job: fewhug, role: launcher, id: run-1, run: r, severity: critical}
            exp_annotations: {summary: "run r: the bus router is gone (the launcher lost it)"}
      - eval_time: 1m30s
        alertname: FewhugRouterDown
        exp_alerts: []

  - interval: 1m
    input_series:
      - series: 'fewhug_actor_state{job="fewhug", role="actor", id="actor-0", run="r", state="waiting_for_learner"}'
        values: '0 1 1 1 1 1'
      - series: 'fewhug_actor_state{job="fewhug", role="actor", id="actor-0", run="r", state="running"}'
        values: '1 0 0 0 0 0'
      - series: 'fewhug_actor_state{job="fewhug", role="actor", id="actor-1", run="r", state="waiting_for_learner"}'
        values: '0 0 0 0 0 0'
      - series: 'fewhug_actor_state{job="fewhug", role="actor", id="actor-1", run="r", state="running"}'
        values: '1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 2m
        alertname: FewhugActorWaiting
        exp_alerts: []
      - eval_time: 4m
        alertname: FewhugActorWaiting
        exp_alerts:
          - exp_labels: {job: fewhug, role: actor, id: actor-0, run: r, state: waiting_for_learner, severity: warning}
            exp_annotations: {summary: "actor-0 of run r is waiting_for_learner for 2 minutes"}

  - interval: 1m
    input_series:
      - series: 'fewhug_env_steps_total{job="fewhug", role="learner", id="learner", run="r"}'
        values: '0+100x10 1000x20'
    alert_rule_test:
      - eval_time: 9m
        alertname: FewhugNoEnvSteps
        exp_alerts: []
      - eval_time: 25m
        alertname: FewhugNoEnvSteps
        exp_alerts:
          - exp_labels: {job: fewhug, role: learner, id: learner, run: r, severity: warning}
            exp_annotations: {summary: "run r: no env steps reached the learner for 10 minutes"}

  - interval: 1m
    input_series:
      - series: 'fewhug_policy_lag_versions{job="fewhug", role="actor", id="actor-1", run="r"}'
        values: '100 3000x10'
      - series: 'fewhug_policy_lag_versions{job="fewhug", role="actor", id="actor-0", run="r"}'
        values: '100x10'
    alert_rule_test:
      - eval_time: 8m
        alertname: FewhugPolicyLagHigh
        exp_alerts:
          - exp_labels: {job: fewhug, role: actor, id: actor-1, run: r, severity: warning}
            exp_annotations: {summary: "actor-1 of run r acts with a policy 3000 versions old"}

  - interval: 1m
    input_series:
      - series: 'fewhug_learner_backlog_steps{job="fewhug", role="learner", id="learner", run="r"}'
        values: '200 9000x10'
    alert_rule_test:
      - eval_time: 3m
        alertname: FewhugLearnerBacklogHigh
        exp_alerts: []
      - eval_time: 8m
        alertname: FewhugLearnerBacklogHigh
        exp_alerts:
          - exp_labels: {job: fewhug, role: learner, id: learner, run: r, severity: warning}
            exp_annotations: {summary: "run r: the learner is 9000 env steps behind"}

  - interval: 1m
    input_series:
      - series: 'fewhug_breadcrumb_fallbacks_total{job="fewhug", role="actor", id="actor-0", run="r", why="true_goal"}'
        values: '0+30x20'
      - series: 'fewhug_episodes_total{job="fewhug", role="actor", id="actor-0", run="r"}'
        values: '0+60x20'
      - series: 'fewhug_breadcrumb_fallbacks_total{job="fewhug", role="actor", id="actor-0", run="ok", why="true_goal"}'
        values: '0+1x20'
      - series: 'fewhug_episodes_total{job="fewhug", role="actor", id="actor-0", run="ok"}'
        values: '0+60x20'
    alert_rule_test:
      - eval_time: 10m
        alertname: FewhugBreadcrumbFallbacksRising
        exp_alerts:
          - exp_labels: {run: r, severity: warning}
            exp_annotations: {summary: "run r: actors fall back on 50% of breadcrumbs"}

  - interval: 1m
    input_series:
      - series: 'fewhug_recorder_lost_total{job="fewhug", role="recorder", id="recorder", run="r"}'
        values: '0 0 0 5 5 5 5'
      - series: 'fewhug_recorder_lost_total{job="fewhug", role="recorder", id="recorder", run="ok"}'
        values: '0 0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 4m
        alertname: FewhugRecorderLosing
        exp_alerts:
          - exp_labels: {job: fewhug, role: recorder, id: recorder, run: r, severity: critical}
            exp_annotations: {summary: "run r: the recording is losing messages"}

  - interval: 1m
    input_series:
      - series: 'fewhug_recorder_disk_free_bytes{job="fewhug", role="recorder", id="recorder", run="r"}'
        values: '5e9 5e8x5'
    alert_rule_test:
      - eval_time: 4m
        alertname: FewhugDiskNearlyFull
        exp_alerts:
          - exp_labels: {job: fewhug, role: recorder, id: recorder, run: r, severity: warning}
            exp_annotations: {summary: "run r: 476.8MiB left where the recording is written"}

  - interval: 1m
    input_series:
      - series: 'fewhug_gateway_queue_depth{job="fewhug", role="gateway", id="gateway-auto", run="r"}'
        values: '3x30'
      - series: 'fewhug_gateway_answers_total{job="fewhug", role="gateway", id="gateway-auto", run="r", answer="left"}'
        values: '5x30'
      - series: 'fewhug_gateway_queue_depth{job="fewhug", role="gateway", id="gateway-auto", run="ok"}'
        values: '3x30'
      - series: 'fewhug_gateway_answers_total{job="fewhug", role="gateway", id="gateway-auto", run="ok", answer="left"}'
        values: '0+2x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: FewhugNoLabelsWhileQuestionsWait
        exp_alerts:
          - exp_labels: {job: fewhug, role: gateway, id: gateway-auto, run: r, severity: warning}
            exp_annotations: {summary: "run r: 3 questions wait and no answer came for 15 minutes"}

  - interval: 1m
    input_series:
      - series: 'fewhug_success_rate{job="fewhug", role="learner", id="learner", run="r"}'
        values: '0 0.5 0.9 1 1 0.2x20'
      - series: 'fewhug_success_rate{job="fewhug", role="learner", id="learner", run="ok"}'
        values: '0 0.1 0.2 0.3 0.3 0.3x20'
    alert_rule_test:
      - eval_time: 10m
        alertname: FewhugSuccessCollapsed
        exp_alerts: []
      - eval_time: 17m
        alertname: FewhugSuccessCollapsed
        exp_alerts:
          - exp_labels: {job: fewhug, role: learner, id: learner, run: r, severity: warning}
            exp_annotations: {summary: "run r: success fell to 0.2 after reaching 0.9"}
