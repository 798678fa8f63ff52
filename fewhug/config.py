"""FewHug's one configuration system.

Every component has a dataclass here with one docstring line per field. A run's
configuration is built in three layers, later ones winning:

1. the dataclass defaults below, with the env's preset applied (registered with the env: ``envs/presets.py``);
2. a YAML or JSON file (``--config FILE``), nested like the dataclasses;
3. command-line flags (``--policy.lr 1e-3``), parsed by tyro from these classes.

An unknown key, a value of the wrong type or an invalid value raises
``ConfigError`` naming the field (e.g. ``selector.temperature``).
"""

from __future__ import annotations

import dataclasses
import json
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import dacite
import tyro
import yaml

METHODS = ("fewhug", "oracle", "gcsl", "uniform")
BASELINES = ("ppo_sparse", "ppo_dense", "human_preferences", "ddl")
"""The PPO baselines (learner/baselines/): methods of fewhug train only, with SB3's own loop."""
LABELLER_PROFILES = ("perfect", "noisy", "dont_know", "flip", "left_bias", "adversarial", "silent")


class ConfigError(ValueError):
    """A configuration value is unknown or invalid; the message names the field."""


# A JSON object on the command line, e.g. --env-kwargs '{"goal": [0.3, 0.3]}'.
JsonDict = Annotated[
    dict[str, Any],
    tyro.constructors.PrimitiveConstructorSpec(
        nargs=1,
        metavar="JSON",
        instance_from_str=lambda args: _parse_json_object(args[0]),
        is_instance=lambda x: isinstance(x, dict),
        str_from_instance=lambda x: [json.dumps(x)],
    ),
]


def _parse_json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"not valid JSON ({e})") from None
    if not isinstance(value, dict):
        raise ValueError("must be a JSON object like '{\"goal\": [0.3, 0.3]}'")
    return value


@dataclass
class NetworkConfig:
    """Architecture shared by the policy and the goal selector (paper B.0.1)."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    """MLP trunk widths; the paper's policy uses 400 600 600 300."""
    fourier_features: bool = True
    """Prepend a learned Fourier layer with 40 x input-dim features."""
    fourier_scale: float = 0.5
    """Variance of the Fourier layer's initial weights is fourier_scale / input_dim."""
    input_range: tuple[float, float] | None = None
    """Rescale every input coordinate from [lo, hi] to [-1, 1] before the first layer (None: as is)."""
    coordinate_scale: tuple[float, ...] | None = None
    """Multiply each state coordinate (and the goal's same one) by this after input_range (None: all 1)."""
    conv_channels: tuple[int, ...] = (16, 32, 32)
    """Image inputs only: channels of the conv encoder's layers (first stride 4, then stride 2)."""
    image_features: int = 64
    """Image inputs only: the conv encoder's output features per image (state and goal each)."""


@dataclass
class PolicyConfig:
    """The goal-conditioned policy and its GCSL learner."""

    net: NetworkConfig = field(default_factory=NetworkConfig)
    """Policy network architecture."""
    lr: float = 5e-4
    """Adam learning rate."""
    batch_size: int = 100
    """Relabelled (state, goal, action) samples per gradient step."""
    max_grad_norm: float = 5.0
    """Gradient-norm clip."""
    replay_ratio: float = 150.0
    """Relabelled gradient samples per collected env step (paper's code: ~150 for four rooms)."""
    buffer_trajectories: int = 5000
    """Replay buffer capacity in trajectories (oldest dropped first)."""
    action_bins: int = 0
    """Box actions: 0 = tanh-Gaussian head; N > 0 = categorical over an N^d grid of cells (d <= 2; multimodal)."""
    mixture_components: int = 1
    """Box actions: K > 1 = a mixture of K tanh-Gaussians (multimodal; greedy = mean of the likeliest)."""
    blocked_weight: float = 0.0
    """Discrete actions: weight of a loss -log(1 - pi(a | s, g)) on actions that changed nothing at s (0: off)."""
    precision: Literal["float32", "bfloat16"] = "float32"
    """Training's matrix products: float32, or bfloat16 under autocast (weights, Fourier layer, loss stay float32)."""


@dataclass
class SelectorConfig:
    """The goal selector f(s, g) trained on comparisons with the Bradley-Terry loss."""

    net: NetworkConfig = field(default_factory=NetworkConfig)
    """Selector network architecture."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 64
    """Comparisons per gradient step."""
    steps_per_round: int = 200
    """Gradient steps after each batch of new labels (one new selector version per round)."""
    label_buffer_size: int = 5000
    """Comparisons kept (FIFO); 'don't know' answers are kept but not trained on."""
    temperature: float = 1.0
    """Softmax temperature over z-scored selector distances when sampling breadcrumbs."""
    score_scale: Literal["zscore", "rank"] = "zscore"
    """Breadcrumb softmax over the z-scores of f, or of f's ranks among the candidates (outliers cannot flatten it)."""
    true_goal_prob: float = 0.0
    """Probability of commanding the true goal instead of a breadcrumb (every method; paper section 3)."""
    true_goal_once_reached: bool = False
    """Once an explored trajectory has reached the true goal (the env's success test; vector goals): command it."""
    num_candidates: int = 1000
    """Visited states scored per breadcrumb draw."""
    candidates: Literal["all", "recent"] = "recent"
    """Draw candidates from every visited state, or from the last states of recent trajectories."""
    candidate_trajectories: int = 20
    """'recent': the last this many trajectories ..."""
    candidate_steps: int = 20
    """... their last this many states."""
    freeze_after_labels: int | None = None
    """Stop training the selector once this many labels were used (robustness ablation)."""
    goal_choice: Literal["learned", "closest_pick"] = "learned"
    """fewhug: breadcrumbs from a 'learned' f, or 'closest_pick': the state the labeller judged closest (Fig. 3.6)."""
    min_round_interval_s: float = 5.0
    """Service: seconds at least between training rounds; answers meanwhile wait (fewhug train: a round per batch)."""


@dataclass
class DDLConfig:
    """The ddl baseline's dynamical distance (learner/baselines/ddl.py; paper Table B.2); its net is selector.net's."""

    lr: float = 5e-4
    """Adam learning rate."""
    batch_size: int = 256
    """State pairs per regression step."""
    buffer_states: int = 20_000
    """States of the most recent episodes regressed on (the distance is the recent policy's)."""
    train_every_episodes: int = 20
    """Train a round after every this many episodes ..."""
    steps_per_round: int = 250
    """... of this many regression steps."""


@dataclass
class PreferencesConfig:
    """The human_preferences baseline's reward (learner/baselines/preferences.py; Christiano et al. 2017)."""

    normalise_reward: bool = True
    """Scale the reward, minus f, to zero mean and unit std over visited states after each round (their
    Sec. 2.2.3; off: raw minus f, whose scale the Bradley-Terry loss leaves free, as before session 22)."""
    normalise_states: int = 1000
    """Visited states (drawn uniformly from the episodes kept) the mean and std are taken over."""


@dataclass
class ExplorationConfig:
    """Rollout to a breadcrumb, then random exploration (paper Algorithm 2)."""

    reach_epsilon: float | None = None
    """Breadcrumb counts as reached within this oracle-free L2 distance (default: env's success radius)."""
    reach_pixel_threshold: float = 0.003
    """Image observations: breadcrumb reached when the mean absolute pixel difference (0-1 scale) is below this."""
    stuck_steps: int = 8
    """Go phase ends when the state has not changed at all for this many steps."""
    explore_steps: int = 20
    """Random steps after the breadcrumb is reached or the go phase ends."""
    sticky_prob: float = 0.25
    """Probability that a random exploration step repeats the previous random action."""
    random_actions: str = "uniform"
    """Random steps: 'uniform' over the action space, or 'env': the env's explore_action (suction envs: at objects)."""
    cut_loops: bool = True
    """Cut detours from stored trajectories (loop erasure); off: cut only the steps that changed nothing."""
    loop_tolerance: float = 0.0
    """Loop erasure: states within this largest absolute difference count as one (0: equal to 1e-5)."""
    horizon_start: int = 20
    """Initial cap on go-phase steps (the growing episode frontier)."""
    horizon_growth: int = 10
    """Go-phase cap grows by this many steps ..."""
    horizon_every: int = 100
    """... every this many episodes, up to the env's T."""
    random_episodes: int = 10
    """First episodes use uniformly random actions only."""


@dataclass
class QueryConfig:
    """Which comparisons are asked, and how often (paper 2.2.1, D.2)."""

    every_episodes: int = 20
    """Ask a batch of comparisons every N episodes."""
    pairs_per_round: int = 4
    """M: comparisons asked per batch."""
    last_trajectories: int = 20
    """K: pairs are drawn from the last K trajectories ..."""
    last_steps: int = 20
    """... from their last k states (mostly the exploration tails)."""
    pair_choice: Literal["uniform", "breadcrumb"] = "uniform"
    """'uniform': both states at random from that pool (the paper); 'breadcrumb': one drawn as a breadcrumb would be."""
    stop_at_goal: bool = False
    """Ask no more once an explored trajectory has reached the true goal (the env's success test; vector goals)."""


@dataclass
class LabellerConfig:
    """Synthetic labeller that answers comparisons from the env's oracle distance."""

    sigma: float = 0.5
    """'noisy': std of the Gaussian noise added to each distance."""
    dont_know_margin: float = 0.25
    """'dont_know': answer "don't know" when |d1 - d2| < this."""
    flip_prob: float = 0.2
    """'flip': probability of giving the wrong answer."""
    left_prob: float = 0.3
    """'left_bias': probability of answering 'left' whatever is shown."""
    wrong_goal: tuple[float, ...] | None = None
    """'adversarial': answer as if this were the goal (default: the start state)."""
    silent_after: int = 30
    """'silent': stop answering after this many labels."""


@dataclass
class DemoConfig:
    """Demonstrations (paper D.1): BC pretraining and selector warm start."""

    num_demos: int = 0
    """Scripted demonstrations put in the replay buffer before training (0 = none)."""
    pretrain_steps: int = 2000
    """Behaviour-cloning (relabelled) gradient steps on the demos before exploring."""
    warm_start_pairs: int = 200
    """Later-is-closer comparisons from the demos given to the selector (not counted as labels)."""


@dataclass
class BusConfig:
    """The distributed runner (``fewhug run`` and the processes it starts)."""

    connect: str | None = None
    """Zenoh router endpoint every process connects to (the router listens here). Unset: ``fewhug run``
    picks a free port on 127.0.0.1 (written to OUT/run_config.json); other commands use tcp/127.0.0.1:7447."""
    run_id: str | None = None
    """Separates runs sharing one router (first segment of every key after 'fewhug/'). Unset: ``fewhug run``
    makes a unique one; other commands use 'default'."""
    zenoh_config: str | None = None
    """Zenoh config file (JSON5) for TLS across machines (FewHug adds the user, rules and endpoints on top)."""
    credentials: str | None = None
    """JSON file of identity -> password (fewhug.bus.access): each process connects as its role, and a router
    given it admits only those users, each held to its role. Unset: ``fewhug run`` writes OUT/credentials.json."""
    tls_dir: str | None = None
    """Folder from ``fewhug credentials OUT --tls DIR``: mutual TLS on tls/HOST:PORT (ca.pem and the .pem/.key of
    the user a role connects as; the router's router.pem/.key), and the router's rules name the certificates."""
    open_bus: bool = False
    """``fewhug run`` without credentials or access rules: any local process may join its bus (not advised)."""
    actors: int = 2
    """Actor processes started by ``fewhug run``."""
    learners: int = 1
    """Learner processes (data-parallel GCSL, started by torchrun on this machine; see learner/group.py)."""
    envs_per_actor: int = 1
    """Envs each actor steps in lockstep with one batched policy forward."""
    weights_every_s: float = 0.5
    """The learner publishes policy weights at most this often."""
    collection: Literal["held", "decoupled"] = "held"
    """held: actors pause while the learner's backlog is over ``max_backlog_steps``, so every env step is
    trained on at the replay ratio (real robots: their steps are dear). decoupled: the learner takes in
    everything as it arrives and trains flat out on its freshest data (untrained credit capped at
    ``max_backlog_steps`` steps' worth, the rest skipped and counted); actors pause only when the replay
    ratio met falls below ``min_replay_ratio`` (simulators: wall clock)."""
    min_replay_ratio: float = 30.0
    """decoupled: actors pause while the learner has trained fewer gradient samples per env step taken in
    than this (0: never; the target is ``policy.replay_ratio``)."""
    learner_nice: int = 0
    """Added to the learner processes' Unix niceness (0-19): with decoupled collection on a machine whose cores
    the roles share, 10 lets the actors collect first and the learner train on the CPU left over."""
    max_backlog_steps: int = 300
    """held: actors pause while the learner has more than this many collected steps not yet trained on;
    decoupled: the most untrained env steps the learner carries, and how far below the ratio floor
    collection may run before actors pause."""
    breadcrumb_timeout_s: float = 0.5
    """An actor falls back (last good breadcrumb, else the true goal) when the selector is slower."""
    record: bool = True
    """Record all bus traffic to OUT/mcap."""
    resume: bool = False
    """Learner: continue from OUT/checkpoint.pt (policy, optimiser, counters); replay rebuilt from OUT/mcap."""
    record_weights_every_s: float = 10.0
    """Record policy weights at most this often (0: every one; at the 256-256 default net ~0.3 MB each, every
    10 s is ~100 MB an hour instead of ~2 GB); the learner's statuses record every version number."""
    record_views: bool = True
    """Also record trajectories, questions, answers, statuses and controls as JSON with a JSON Schema
    (channels ``<stream>/view``), which third-party viewers such as Foxglove decode."""
    record_errors: Literal["warn", "stop"] = "warn"
    """A recording write error (full disk, read-only folder): warn (counted, on the progress line and the
    dashboard; the recorder retries every 2 s and the run goes on) or stop the run."""
    restart_limit: int = 5
    """``fewhug run`` restarts a role that dies at most this many times per ``restart_window_s``, then fails."""
    restart_window_s: float = 600.0
    """The window the restart limit counts over (seconds)."""
    restart_backoff_s: float = 1.0
    """Wait before a role's first restart; doubled for each further restart in the window, at most 30 s."""
    learner_timeout_s: float = 15.0
    """Actors pause (holding what they collected) when the learner's status is older than this."""
    watchdog_s: float = 300.0
    """A role whose main loop has not beaten its heartbeat (fewhug.watchdog) for this long is hung: ``fewhug run``
    kills and restarts it as if it had died (systemd: WatchdogSec=, the same); a child still starting must show a sign
    of life (its log grows, its main thread runs) as often. 0: off. 300: the longest gap measured in healthy runs on
    a loaded 2-core machine was 4.5 s (bench/results/heartbeat_gaps.json; README, "Running for a week")."""
    start_wait_s: float = 0.0
    """The longest ``fewhug run`` waits for a child to start (the router to listen, the gateway to write
    OUT/gateway.json). 0: no limit, as long as the child lives and shows a sign of life (``watchdog_s``)."""
    stop_grace_s: float = 120.0
    """A role's time to end once its main loop has (the learner's summary and plots) before it is killed; ``fewhug
    run`` gives its other roles 5 s once it stops them."""


@dataclass
class RobotConfig:
    """Robot-time operation of the actors' envs (fewhug.actors.robot). A real robot's env declares its control
    rate, manual resets, safe action and time limit itself (fewhug.envs.robot_time); these simulate one."""

    simulate_step_s: float = 0.0
    """Wrap each actor's env in RobotTime: a step returns at the next tick of a clock with this period, as on
    hardware (0: off). The learner still evaluates in plain simulation."""
    simulate_manual_reset: bool = False
    """With simulate_step_s: every reset waits for an operator's ``fewhug actor reset-done``."""
    simulate_max_episode_s: float | None = None
    """With simulate_step_s: an episode's wall-clock limit in seconds (None: only its step limit)."""


@dataclass
class GatewayConfig:
    """The label gateway: a web page where people (and synthetic annotators) answer comparisons."""

    enabled: bool = False
    """``fewhug run`` starts the gateway, and labels come through it instead of the bus labeller."""
    synthetic_annotators: int = 1
    """With the gateway on: synthetic annotators answering through its HTTP API (0 = people only)."""
    host: str = "127.0.0.1"
    """Address to bind. Public hosting: keep 127.0.0.1 behind a TLS reverse proxy (deploy/README.md)."""
    port: int = 8700
    """HTTP port (0 = pick a free one; the chosen URL is written to OUT/gateway.json)."""
    db: Path | None = None
    """SQLite database of questions and answers (default OUT/labels.sqlite)."""
    invite_tokens: tuple[str, ...] = ()
    """Invite tokens accepted in links (?invite=...); one is generated and stored if none exist."""
    admin_token: str | None = None
    """Token for the admin page and API (generated and stored in the database if not set)."""
    question_timeout_s: float = 30.0
    """Seconds an annotator has per question (the page's countdown); then it is a timeout."""
    lease_grace_s: float = 10.0
    """Extra seconds a lease is held past the countdown for slow networks; later answers get a 410."""
    prefetch: int = 1
    """Questions leased ahead to each annotator so the next one's images are already loaded."""
    batch_size: int = 20
    """Answers per batch; each completed batch shows a completion code."""
    completion_url: str | None = None
    """Where the page sends an annotator after a batch, with {code} filled in (e.g. Prolific's)."""
    rate_per_s: float = 5.0
    """Per-annotator request rate limit (token bucket refill per second; joins: 10x per address); past it: 429."""
    rate_burst: int = 20
    """Per-annotator burst allowance of the rate limit."""
    max_body_bytes: int = 16_384
    """Largest request body accepted; larger: 413."""
    cors_origins: tuple[str, ...] = ()
    """Origins allowed to call the API from other sites (empty = CORS closed)."""
    gold_fraction: float = 0.0
    """Fraction of extra gold questions (answer known from the env's oracle) mixed in for quality."""
    image_px: int = 256
    """Side of the images shown to annotators."""


@dataclass
class TrainConfig:
    """``fewhug train``: one process runs the paper's Algorithm 1 top to bottom."""

    env: str = "four_rooms"
    """Registered env name (see ``fewhug envs``), or your own: ``package.module:ClassName`` / ``module:name``."""
    method: Literal["fewhug", "oracle", "gcsl", "uniform", "ppo_sparse", "ppo_dense", "human_preferences",
                    "ddl"] = "fewhug"
    """Breadcrumb choice: learned selector, true distance, always the true goal, or lowest density; or a PPO
    baseline on the env's sparse reward, its oracle distance, a reward learned from the comparisons or a
    dynamical distance to the labeller's pick (learner/baselines/; fewhug train only)."""
    seed: int = 0
    """Seeds the env, torch and every sampler."""
    budget_steps: int = 100_000
    """Training env steps (evaluation steps are not counted); 0 with demos: behaviour cloning alone."""
    labeller: Literal["perfect", "noisy", "dont_know", "flip", "left_bias", "adversarial", "silent"] = "perfect"
    """Synthetic labeller profile (its parameters are under labeller-params)."""
    env_kwargs: JsonDict = field(default_factory=dict)
    """Keyword arguments for the env, as a JSON object, e.g. '{"goal": [0.3, 0.3]}'."""
    out: Path = Path("runs/train")
    """Output directory: metrics.jsonl, summary.json, checkpoint.pt, plots/."""
    target_success: float = 0.9
    """Success rate that counts as solved."""
    full_budget: bool = False
    """Keep training after two consecutive evaluations at the target."""
    eval_every_steps: int = 2500
    """Evaluate after every this many training env steps."""
    eval_episodes: int = 10
    """Greedy episodes per evaluation, commanding the true goal."""
    device: str = "auto"
    """Torch device: auto (GPU when present), cpu or cuda."""
    progress: bool = True
    """Show the live progress bar."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """Policy and GCSL learner."""
    selector: SelectorConfig = field(default_factory=SelectorConfig)
    """Goal selector."""
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    """Rollout and exploration."""
    queries: QueryConfig = field(default_factory=QueryConfig)
    """Comparison queries."""
    ddl: DDLConfig = field(default_factory=DDLConfig)
    """The ddl baseline's dynamical distance."""
    preferences: PreferencesConfig = field(default_factory=PreferencesConfig)
    """The human_preferences baseline's reward."""
    labeller_params: LabellerConfig = field(default_factory=LabellerConfig)
    """Synthetic labeller parameters."""
    demos: DemoConfig = field(default_factory=DemoConfig)
    """Demonstrations."""
    bus: BusConfig = field(default_factory=BusConfig)
    """Distributed runner (ignored by ``fewhug train``)."""
    gateway: GatewayConfig = field(default_factory=GatewayConfig)
    """Label gateway (web page for people; used by ``fewhug run`` and ``fewhug gateway``)."""
    robot: RobotConfig = field(default_factory=RobotConfig)
    """Robot-time operation of the actors' envs (control rate, pause / e-stop, manual resets)."""


# -- validation ---------------------------------------------------------------------

def _check(cond: bool, name: str, why: str) -> None:
    if not cond:
        raise ConfigError(f"{name}: {why}")


def _check_literals(obj: Any, prefix: str = "") -> None:
    """Every Literal field holds one of its values: the CLI and config files check them when parsing, a
    config built or changed in Python (``dataclasses.replace``) is checked only here."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, hint = getattr(obj, f.name), hints[f.name]
        if dataclasses.is_dataclass(value):
            _check_literals(value, f"{prefix}{f.name}.")
        elif typing.get_origin(hint) is Literal:
            allowed = ", ".join(map(str, typing.get_args(hint)))
            _check(value in typing.get_args(hint), f"{prefix}{f.name}", f"must be one of {allowed}; got {value!r}")


def validate(cfg: TrainConfig) -> TrainConfig:
    """Raise ConfigError naming the first invalid field; return cfg unchanged otherwise."""
    _check_literals(cfg)
    _check(cfg.budget_steps > 0 or (cfg.budget_steps == 0 and cfg.demos.num_demos > 0), "budget_steps",
           "must be > 0 (0 only with demos.num_demos > 0: behaviour cloning alone, evaluated at 0 env steps)")
    _check(0.0 < cfg.target_success <= 1.0, "target_success", "must be in (0, 1]")
    _check(cfg.eval_every_steps > 0, "eval_every_steps", "must be > 0")
    _check(cfg.eval_episodes >= 1, "eval_episodes", "must be >= 1")
    _check(not (cfg.method in BASELINES and cfg.demos.num_demos),
           "demos.num_demos", "the PPO baselines take no demonstrations")
    _check(1 <= cfg.policy.mixture_components <= 32, "policy.mixture_components", "must be in [1, 32]")
    _check(cfg.policy.mixture_components == 1 or cfg.policy.action_bins == 0, "policy.mixture_components",
           "a mixture and a grid head (policy.action_bins) exclude each other")
    _check(0 <= cfg.policy.action_bins <= 100, "policy.action_bins", "must be in [0, 100] (0: the Gaussian head)")
    _check(cfg.device in ("auto", "cpu", "cuda") or cfg.device.startswith("cuda:"), "device",
           "must be auto, cpu, cuda or cuda:N")
    for prefix, net in (("policy.net", cfg.policy.net), ("selector.net", cfg.selector.net)):
        _check(len(net.hidden_sizes) >= 1 and all(h > 0 for h in net.hidden_sizes),
               f"{prefix}.hidden_sizes", "needs at least one positive width")
        _check(net.fourier_scale > 0, f"{prefix}.fourier_scale", "must be > 0")
        _check(len(net.conv_channels) >= 1 and all(c > 0 for c in net.conv_channels),
               f"{prefix}.conv_channels", "needs at least one positive channel count")
        _check(net.image_features >= 1, f"{prefix}.image_features", "must be >= 1")
        _check(net.input_range is None or (len(net.input_range) == 2 and net.input_range[0] < net.input_range[1]),
               f"{prefix}.input_range", "must be two numbers lo < hi")
        _check(net.coordinate_scale is None or (len(net.coordinate_scale) >= 1
                                                and all(c > 0 for c in net.coordinate_scale)),
               f"{prefix}.coordinate_scale", "must be positive numbers, one per state coordinate")
    p = cfg.policy
    _check(p.lr > 0, "policy.lr", "must be > 0")
    _check(p.batch_size >= 1, "policy.batch_size", "must be >= 1")
    _check(p.max_grad_norm > 0, "policy.max_grad_norm", "must be > 0")
    _check(p.replay_ratio >= 0, "policy.replay_ratio", "must be >= 0")
    _check(p.buffer_trajectories >= 1, "policy.buffer_trajectories", "must be >= 1")
    _check(p.blocked_weight >= 0, "policy.blocked_weight", "must be >= 0")
    s = cfg.selector
    _check(s.lr > 0, "selector.lr", "must be > 0")
    _check(s.batch_size >= 1, "selector.batch_size", "must be >= 1")
    _check(s.steps_per_round >= 0, "selector.steps_per_round", "must be >= 0")
    _check(s.label_buffer_size >= 1, "selector.label_buffer_size", "must be >= 1")
    _check(s.temperature > 0, "selector.temperature", "must be > 0")
    _check(s.min_round_interval_s >= 0, "selector.min_round_interval_s", "must be >= 0")
    _check(0.0 <= s.true_goal_prob <= 1.0, "selector.true_goal_prob", "must be in [0, 1]")
    _check(s.num_candidates >= 1, "selector.num_candidates", "must be >= 1")
    _check(s.freeze_after_labels is None or s.freeze_after_labels >= 0, "selector.freeze_after_labels",
           "must be >= 0")
    e = cfg.exploration
    _check(e.reach_epsilon is None or e.reach_epsilon > 0, "exploration.reach_epsilon", "must be > 0")
    _check(e.reach_pixel_threshold > 0, "exploration.reach_pixel_threshold", "must be > 0")
    _check(e.stuck_steps >= 1, "exploration.stuck_steps", "must be >= 1")
    _check(e.explore_steps >= 0, "exploration.explore_steps", "must be >= 0")
    _check(0.0 <= e.sticky_prob <= 1.0, "exploration.sticky_prob", "must be in [0, 1]")
    _check(e.random_actions in ("uniform", "env"), "exploration.random_actions", "must be uniform or env")
    _check(e.loop_tolerance >= 0, "exploration.loop_tolerance", "must be >= 0")
    _check(e.horizon_start >= 1, "exploration.horizon_start", "must be >= 1")
    _check(e.horizon_growth >= 0, "exploration.horizon_growth", "must be >= 0")
    _check(e.horizon_every >= 1, "exploration.horizon_every", "must be >= 1")
    _check(e.random_episodes >= 0, "exploration.random_episodes", "must be >= 0")
    q = cfg.queries
    _check(q.every_episodes >= 1, "queries.every_episodes", "must be >= 1")
    _check(q.pairs_per_round >= 0, "queries.pairs_per_round", "must be >= 0")
    _check(q.last_trajectories >= 1, "queries.last_trajectories", "must be >= 1")
    _check(q.last_steps >= 2, "queries.last_steps", "must be >= 2")
    d = cfg.ddl
    _check(d.lr > 0, "ddl.lr", "must be > 0")
    _check(d.batch_size >= 1, "ddl.batch_size", "must be >= 1")
    _check(d.buffer_states >= 1, "ddl.buffer_states", "must be >= 1")
    _check(d.train_every_episodes >= 1, "ddl.train_every_episodes", "must be >= 1")
    _check(d.steps_per_round >= 0, "ddl.steps_per_round", "must be >= 0")
    _check(cfg.preferences.normalise_states >= 2, "preferences.normalise_states", "must be >= 2")
    lab = cfg.labeller_params
    _check(lab.sigma >= 0, "labeller_params.sigma", "must be >= 0")
    _check(lab.dont_know_margin >= 0, "labeller_params.dont_know_margin", "must be >= 0")
    _check(0.0 <= lab.flip_prob <= 1.0, "labeller_params.flip_prob", "must be in [0, 1]")
    _check(0.0 <= lab.left_prob <= 1.0, "labeller_params.left_prob", "must be in [0, 1]")
    _check(lab.silent_after >= 0, "labeller_params.silent_after", "must be >= 0")
    b = cfg.bus
    _check(b.actors >= 1, "bus.actors", "must be >= 1")
    _check(b.learners >= 1, "bus.learners", "must be >= 1")
    _check(b.envs_per_actor >= 1, "bus.envs_per_actor", "must be >= 1")
    _check(b.weights_every_s > 0, "bus.weights_every_s", "must be > 0")
    _check(b.max_backlog_steps >= 1, "bus.max_backlog_steps", "must be >= 1")
    _check(b.min_replay_ratio >= 0, "bus.min_replay_ratio", "must be >= 0")
    _check(0 <= b.learner_nice <= 19, "bus.learner_nice", "must be 0-19 (a process may only lower its own priority)")
    _check(b.breadcrumb_timeout_s > 0, "bus.breadcrumb_timeout_s", "must be > 0")
    _check(b.restart_limit >= 0, "bus.restart_limit", "must be >= 0 (0: a role that dies fails the run)")
    _check(b.restart_window_s > 0, "bus.restart_window_s", "must be > 0")
    _check(b.restart_backoff_s >= 0, "bus.restart_backoff_s", "must be >= 0")
    _check(b.learner_timeout_s > 0, "bus.learner_timeout_s", "must be > 0")
    _check(b.watchdog_s >= 0, "bus.watchdog_s", "must be >= 0 (0: no watchdog)")
    _check(b.start_wait_s >= 0, "bus.start_wait_s", "must be >= 0 (0: no limit while the child shows a sign of life)")
    _check(b.stop_grace_s > 0, "bus.stop_grace_s", "must be > 0")
    g = cfg.gateway
    _check(g.synthetic_annotators >= 0, "gateway.synthetic_annotators", "must be >= 0")
    _check(0 <= g.port <= 65535, "gateway.port", "must be in [0, 65535]")
    _check(g.question_timeout_s > 0, "gateway.question_timeout_s", "must be > 0")
    _check(g.lease_grace_s >= 0, "gateway.lease_grace_s", "must be >= 0")
    _check(g.prefetch >= 0, "gateway.prefetch", "must be >= 0")
    _check(g.batch_size >= 1, "gateway.batch_size", "must be >= 1")
    _check(g.rate_per_s > 0, "gateway.rate_per_s", "must be > 0")
    _check(g.rate_burst >= 1, "gateway.rate_burst", "must be >= 1")
    _check(g.max_body_bytes >= 256, "gateway.max_body_bytes", "must be >= 256")
    _check(0.0 <= g.gold_fraction <= 1.0, "gateway.gold_fraction", "must be in [0, 1]")
    _check(32 <= g.image_px <= 1024, "gateway.image_px", "must be in [32, 1024]")
    _check(g.completion_url is None or "{code}" in g.completion_url, "gateway.completion_url",
           "must contain {code}")
    _check(g.completion_url is None or g.completion_url.startswith(("https://", "http://")),
           "gateway.completion_url", "must be an http(s) URL")
    # the tokens people's links carry: what the join request accepts (labeller_gateway.app.TOKEN)
    _check(all(re.fullmatch(r"[A-Za-z0-9_.-]{1,200}", t) for t in g.invite_tokens), "gateway.invite_tokens",
           "may use letters, digits, '_', '.' and '-' only (200 at most)")
    _check(g.admin_token is None or re.fullmatch(r"[A-Za-z0-9_.-]{16,200}", g.admin_token) is not None,
           "gateway.admin_token", "must be 16 to 200 letters, digits, '_', '.' or '-'")
    d = cfg.demos
    _check(d.num_demos >= 0, "demos.num_demos", "must be >= 0")
    _check(d.pretrain_steps >= 0, "demos.pretrain_steps", "must be >= 0")
    _check(d.warm_start_pairs >= 0, "demos.warm_start_pairs", "must be >= 0")
    return cfg


# -- building a config from layers --------------------------------------------------

def _deep_merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for k, v in override.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


_TUPLE_FIELDS = dacite.Config(strict=True, cast=[tuple, Path])


def _check_shapes(cls: type, data: Any, prefix: str = "") -> None:
    """What dacite's casts would raise a bare TypeError for, named by field: a section that is not a
    mapping, a list field given a scalar (``hidden_sizes: 256``)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a mapping of fields, got {data!r}")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, hint = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint):
            _check_shapes(hint, value, f"{prefix}{f.name}.")
        elif typing.get_origin(hint) is tuple or tuple in typing.get_args(hint) or any(
                typing.get_origin(a) is tuple for a in typing.get_args(hint)):
            if value is not None and not isinstance(value, (list, tuple)):
                raise ConfigError(f"{prefix}{f.name}: expected a list, got {value!r}")


def from_dict(data: dict[str, Any], cls: type = TrainConfig):
    """Build a config dataclass from a nested dict; unknown keys and wrong types name the field."""
    _check_shapes(cls, data)
    try:
        return dacite.from_dict(cls, data, config=_TUPLE_FIELDS)
    except dacite.UnexpectedDataError as e:
        raise ConfigError(f"unknown field(s): {', '.join(sorted(e.keys))}") from None
    except dacite.WrongTypeError as e:
        raise ConfigError(f"{e.field_path}: expected {e.field_type}, got {e.value!r}") from None
    except dacite.DaciteError as e:
        raise ConfigError(str(e)) from None


def load_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON config file into a nested dict; what is wrong with it is one ConfigError line."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(f"--config {path}: {e.strerror or e}") from None
    try:
        data = json.loads(text) if str(path).endswith(".json") else yaml.safe_load(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"--config {path}: JSON error at line {e.lineno}, column {e.colno}: {e.msg}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"--config {path}: YAML error{where}: {getattr(e, 'problem', None) or e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of field names")
    return data


def defaults_for(env: str, file_data: dict[str, Any] | None = None) -> TrainConfig:
    """Dataclass defaults + the env's preset + a config file's values (not yet validated)."""
    from fewhug.envs import preset  # registered with the env (envs/presets.py); here: fewhug.envs needs gymnasium

    data = dataclasses.asdict(TrainConfig())
    data = _deep_merge(data, preset(env))
    data = _deep_merge(data, file_data or {})
    data["env"] = env
    return from_dict(data)


def to_dict(cfg) -> dict[str, Any]:
    """JSON-friendly nested dict of a config (Paths as strings)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
