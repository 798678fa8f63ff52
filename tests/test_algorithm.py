"""The algorithm pieces on their own: relabelling, Bradley-Terry, samplers, rollout, labellers."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy import stats

from fewhug.actors.rollout import ExplorationActor, blocked_steps, cut_loops, cut_unchanged
from fewhug.config import ExplorationConfig, LabellerConfig, NetworkConfig, QueryConfig, SelectorConfig
from fewhug.labeller_gateway.synthetic import SyntheticLabeller
from fewhug.learner.policy import GoalConditionedPolicy
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.selector.breadcrumbs import (
    LowDensitySampler,
    OracleSampler,
    RememberedDistance,
    SelectorSampler,
    SometimesTrueGoal,
    softmax_probs,
)
from fewhug.selector.model import GoalSelector, bradley_terry_loss, net_distance
from fewhug.selector.queries import choose_pairs
from fewhug.types import Comparison, Trajectory

torch.set_num_threads(1)


def line_trajectory(n: int, offset: float = 0.0) -> Trajectory:
    """States 0..n on a line (x = t + offset); action t is the index t, so t1 < t2 is checkable."""
    xs = (np.arange(n + 1, dtype=np.float32) + offset)[:, None]
    return Trajectory(observations=xs, achieved_goals=xs, actions=np.arange(n), commanded_goal=xs[-1])


def test_relabelling_yields_only_future_goals():
    buffer = TrajectoryBuffer(capacity=10)
    for k in range(5):
        buffer.add(line_trajectory(3 + 4 * k, offset=1000.0 * k))
    obs, goals, actions = buffer.sample_relabelled(5000, np.random.default_rng(0))
    t1 = obs[:, 0] % 1000
    t2 = goals[:, 0] % 1000
    assert np.all(obs[:, 0] // 1000 == goals[:, 0] // 1000), "goal from another trajectory"
    assert np.all(t2 > t1), "goal is not strictly in the future"
    assert np.array_equal(actions, t1.astype(int)), "target is not the action at t1"
    # every future offset occurs, including the last state
    assert set(np.unique(t2 - t1)) >= {1.0, 2.0, 3.0}


def test_query_pairs_come_from_the_recent_tails_and_can_focus_on_breadcrumbs():
    buffer = TrajectoryBuffer(capacity=10)
    for k in range(5):
        buffer.add(line_trajectory(9, offset=1000.0 * k))
    cfg = QueryConfig(pairs_per_round=400, last_trajectories=3, last_steps=4)
    pool = {float(x) for k in (2, 3, 4) for x in 1000.0 * k + np.arange(6, 10)}
    favourite = 3007.0  # the one state the breadcrumb sampler would pick

    def probs(states):
        return (states[:, 0] == favourite).astype(float)

    uniform = choose_pairs(buffer, cfg, np.random.default_rng(0), probs)  # pair_choice "uniform": probs unused
    assert {float(s[0]) for pair in uniform for s in pair} == pool
    assert all(a[0] != b[0] for a, b in uniform)
    assert np.mean([favourite in (a[0], b[0]) for a, b in uniform]) < 0.3  # 2 of 12 states: about 1/6

    cfg.pair_choice = "breadcrumb"
    focused = choose_pairs(buffer, cfg, np.random.default_rng(0), probs)
    assert all(favourite in (a[0], b[0]) and a[0] != b[0] for a, b in focused)
    assert {float(s[0]) for pair in focused for s in pair} == pool  # the other side ranges over the pool
    left = np.mean([a[0] == favourite for a, _ in focused])
    assert 0.4 < left < 0.6, left  # shown on either side (position bias must not tell the answer)


def test_buffer_capacity_drops_oldest_and_ignores_empty():
    buffer = TrajectoryBuffer(capacity=2)
    buffer.add(line_trajectory(0))  # no transition: not stored
    assert len(buffer) == 0
    for k in range(3):
        buffer.add(line_trajectory(2, offset=10.0 * k))
    assert len(buffer) == 2 and buffer.trajectories[0].observations[0, 0] == 10.0


def test_bradley_terry_ranks_a_toy():
    """States on a line, goal at 0: trained on comparisons, f must order states by |x|."""
    rng = np.random.default_rng(0)
    selector = GoalSelector(1, SelectorConfig(net=NetworkConfig(hidden_sizes=(32, 32)), steps_per_round=400),
                            torch.device("cpu"), seed=0)
    goal = np.zeros(1, dtype=np.float32)
    for _ in range(200):
        a, b = rng.uniform(0, 1, size=(2, 1)).astype(np.float32)
        selector.labels.add(Comparison(a, b, goal, "left" if abs(a[0]) < abs(b[0]) else "right"))
    selector.labels.add(Comparison(np.ones(1, np.float32), goal, goal, "dont_know"))
    assert len(selector.labels.trainable()) == 200
    assert selector.train_round() and selector.version == 1
    xs = np.linspace(0.05, 0.95, 10, dtype=np.float32)[:, None]
    f = selector.distance(xs, goal)
    assert stats.spearmanr(xs[:, 0], f).statistic > 0.95


def test_bradley_terry_loss_prefers_the_right_order():
    f_close, f_far = torch.tensor([0.0]), torch.tensor([3.0])
    good = bradley_terry_loss(f_close, f_far, torch.tensor([1.0]))
    bad = bradley_terry_loss(f_far, f_close, torch.tensor([1.0]))
    assert good < 0.1 < bad


def test_selector_sampler_frequencies_match_softmax():
    rng = np.random.default_rng(123)
    distances = np.array([0.1, 0.5, 1.0, 2.0, 4.0])
    candidates = np.arange(5, dtype=np.float32)[:, None]
    sampler = SelectorSampler(lambda c, g: distances[c[:, 0].astype(int)], temperature=1.0)
    counts = np.bincount([sampler.choose(candidates, None, rng) for _ in range(20000)], minlength=5)
    p = softmax_probs(distances, 1.0)
    assert p[0] > p[-1] and np.isclose(p.sum(), 1.0)
    chi2 = stats.chisquare(counts, 20000 * p)
    assert chi2.pvalue > 0.001, (counts, 20000 * p)


def test_rank_scaled_breadcrumbs_keep_the_selectors_order_where_outliers_flatten_z_scores():
    """selector.score_scale rank: a selector that scores a few unlabelled states far out (seed 303 of the
    label-budget runs: f up to 2,700 beside -150..150 elsewhere) squeezes every other candidate's z-score
    together, so the z-scored draw is near uniform among them; on ranks the best candidates keep their
    weight, and any order-keeping change of f gives the same draw."""
    from fewhug.config import TrainConfig
    from fewhug.selector.breadcrumbs import make_sampler

    rng = np.random.default_rng(0)
    f = np.concatenate([np.linspace(-150.0, 150.0, 95), rng.uniform(1500.0, 2700.0, 5)])
    rest = slice(0, 95)  # the candidates the selector actually ranks, best first
    z, r = softmax_probs(f, 1.0), softmax_probs(f, 1.0, "rank")
    assert np.isclose(z.sum(), 1.0) and np.isclose(r.sum(), 1.0)
    assert z[rest].max() / z[rest].min() < 2.5  # near uniform over the ones that matter
    assert r[rest].max() / r[rest].min() > 20  # the order kept
    assert np.allclose(softmax_probs(np.exp(f / 500.0), 1.0, "rank"), r)
    # without outliers the two draws are alike
    assert np.allclose(softmax_probs(f[rest], 1.0, "rank"), softmax_probs(f[rest], 1.0), atol=0.01)
    cfg = TrainConfig(env="four_rooms", selector=SelectorConfig(score_scale="rank"))
    assert make_sampler(cfg, lambda c, g: f[c[:, 0].astype(int)], None).scale == "rank"
    with pytest.raises(ValueError, match="zscore or rank"):  # an unknown scale is not z-scored quietly
        SelectorSampler(lambda c, g: f, 1.0, "ranks")


def test_remembered_distance_scores_each_row_once_per_goal_and_matches_the_net():
    net = GoalSelector(2, SelectorConfig(), torch.device("cpu")).net
    scored = []

    def f(states, goal):
        scored.append(len(states))
        return net_distance(net, states, goal)

    remembered, rng = RememberedDistance(f, capacity=500), np.random.default_rng(0)
    pool, goal = rng.normal(size=(300, 2)).astype(np.float32), np.array([0.5, 0.5], np.float32)
    first = remembered(pool[:200], goal)
    np.testing.assert_allclose(first, net_distance(net, pool[:200], goal), rtol=1e-5, atol=1e-6)
    # the next request: most candidates seen before, in another order, some new
    order = rng.permutation(np.arange(100, 300))
    again = remembered(pool[order], goal)
    np.testing.assert_allclose(again, net_distance(net, pool[order], goal), rtol=1e-5, atol=1e-6)
    assert scored == [200, 100]  # only the 100 new rows went through the net
    remembered(pool[:10], -goal)  # another goal is another score
    assert scored[-1] == 10
    remembered(pool[:250], goal)  # past the capacity it starts again rather than grow
    assert scored[-1] == 250 and remembered._rows == 250


def test_remembered_distance_keys_images_by_digest():
    rng = np.random.default_rng(1)
    images = rng.integers(0, 255, size=(20, 8, 8, 3), dtype=np.uint8)
    f = RememberedDistance(lambda s, g: s.reshape(len(s), -1).mean(1).astype(np.float32))
    np.testing.assert_allclose(f(images, images[0]), images.reshape(20, -1).mean(1), rtol=1e-6)
    assert len(next(iter(f._scores.values()))) == 20 and all(len(k) == 16 for k in next(iter(f._scores.values())))


def test_oracle_and_density_samplers():
    rng = np.random.default_rng(0)
    cands = np.array([[0.0, 0.0], [1.0, 1.0], [0.2, 0.1]], dtype=np.float32)
    oracle = OracleSampler(lambda c, g: np.linalg.norm(c - g, axis=-1))
    assert oracle.choose(cands, np.array([0.9, 0.9]), rng) == 1
    cluster = rng.normal(0.0, 0.05, size=(200, 2))
    lonely = np.array([[3.0, 3.0]])
    assert LowDensitySampler(k=5).choose(np.concatenate([cluster, lonely]), None, rng) == 200


def test_sometimes_true_goal_commands_the_goal_at_its_rate_and_otherwise_asks_the_inner_sampler():
    rng = np.random.default_rng(5)
    cands = np.array([[0.0, 0.0], [1.0, 1.0]], dtype=np.float32)
    sampler = SometimesTrueGoal(OracleSampler(lambda c, g: np.linalg.norm(c - g, axis=-1)), p=0.2)
    picks = [sampler.choose(cands, np.array([0.9, 0.9]), rng) for _ in range(5000)]
    n_goal = sum(p is None for p in picks)
    assert stats.binomtest(n_goal, 5000, 0.2).pvalue > 0.001, n_goal
    assert {p for p in picks if p is not None} == {1}  # the rest is the oracle's choice


def test_true_goal_prob_zero_leaves_the_sampler_unwrapped_and_is_validated():
    from fewhug.config import ConfigError, TrainConfig, validate
    from fewhug.selector.breadcrumbs import make_sampler
    assert isinstance(make_sampler(TrainConfig(method="fewhug"), None, None), SelectorSampler)
    cfg = TrainConfig(method="fewhug")
    cfg.selector.true_goal_prob = 0.1
    assert isinstance(make_sampler(cfg, None, None), SometimesTrueGoal)
    cfg.selector.true_goal_prob = 1.5
    with pytest.raises(ConfigError, match="selector.true_goal_prob"):
        validate(cfg)


class Corridor(gym.Env):
    """1-D corridor [0, 1] with a wall at x=0.5 that blocks moving right; actions: 0 stay, 1 left, 2 right."""

    def __init__(self):
        self.observation_space = gym.spaces.Dict({k: gym.spaces.Box(0, 1, (1,), np.float32)
                                                  for k in ("observation", "achieved_goal", "desired_goal")})
        self.action_space = gym.spaces.Discrete(3)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([0.1], dtype=np.float32)
        return self._obs(), {}

    def step(self, a):
        nx = self.x + {0: 0.0, 1: -0.1, 2: 0.1}[int(a)]
        if 0.0 <= nx[0] <= 0.45:
            self.x = nx.astype(np.float32)
        return self._obs(), 0.0, False, False, {}

    def _obs(self):
        x = self.x
        return {"observation": x.copy(), "achieved_goal": x.copy(), "desired_goal": np.array([0.9], np.float32)}

    def is_success(self, achieved, goal):
        return np.abs(np.asarray(achieved) - goal)[..., 0] < 0.05


def test_stuck_detection_ends_the_go_phase_and_cuts_unchanged_steps():
    env = Corridor()
    cfg = ExplorationConfig(stuck_steps=3, explore_steps=4, sticky_prob=1.0)
    actor = ExplorationActor(env, cfg, np.random.default_rng(0))

    def always_right(obs, goal):
        return np.array([2])

    traj = actor.run_episode(always_right, np.array([0.9], np.float32), go_steps=50)
    # 0.1 -> 0.4 in 3 moves, then 3 blocked steps trigger "stuck", then 4 exploration steps
    assert traj.env_steps == 3 + 3 + 4
    assert not traj.reached_breadcrumb
    # stored trajectory has no transition that left the state unchanged
    assert np.all(np.abs(np.diff(traj.observations[:, 0])) > 1e-6)
    assert len(traj.actions) == len(traj.observations) - 1
    # ... but the blocked move is kept apart, once: "right" at the wall changed nothing
    assert traj.blocked_observations[:, 0].tolist() == pytest.approx([0.4]) and traj.blocked_actions.tolist() == [2]


def test_reaching_the_breadcrumb_ends_the_go_phase():
    env = Corridor()
    actor = ExplorationActor(env, ExplorationConfig(stuck_steps=3, explore_steps=0), np.random.default_rng(0))
    traj = actor.run_episode(lambda o, g: np.array([2]), np.array([0.3], np.float32), go_steps=50)
    assert traj.reached_breadcrumb and traj.env_steps == 2


def test_slow_progress_is_not_stuck():
    """A policy that moves every other step is never 'stuck' (the displacement-test pitfall)."""
    env = Corridor()
    actor = ExplorationActor(env, ExplorationConfig(stuck_steps=2, explore_steps=0), np.random.default_rng(0))
    seq = iter([2, 0] * 20)
    traj = actor.run_episode(lambda o, g: np.array([next(seq)]), np.array([0.9], np.float32), go_steps=6)
    assert traj.env_steps == 6


def test_cut_unchanged_keeps_chain_consistent():
    obs = np.array([[0.0], [0.0], [1.0], [1.0], [2.0]])
    o, ag, a = cut_unchanged(obs, obs, np.array([7, 8, 9, 10]))
    assert o[:, 0].tolist() == [0.0, 1.0, 2.0] and a.tolist() == [8, 10]


def test_cut_loops_drops_detours_and_unchanged_steps():
    obs = np.array([[0.0], [1.0], [2.0], [1.0], [3.0], [3.0], [4.0], [0.0], [5.0]])
    o, _, a = cut_loops(obs, obs, np.arange(8))
    # 0 -> ... -> back to 0 at t=7: everything in between was a detour; action 7 left 0 for 5
    assert o[:, 0].tolist() == [0.0, 5.0] and a.tolist() == [7]
    o, _, a = cut_loops(obs[:7], obs[:7], np.arange(6))
    assert o[:, 0].tolist() == [0.0, 1.0, 3.0, 4.0] and a.tolist() == [0, 3, 5]
    # float round-off (x + 0.5 - 0.5 != x) still closes the loop
    x = np.float32(0.1 + 0.2)
    wobble = np.array([[x], [x + np.float32(0.5)], [x + np.float32(0.5) - np.float32(0.5) + np.float32(1e-7)]])
    o, _, a = cut_loops(wobble, wobble, np.array([1, 2]))
    assert len(o) == 1 and len(a) == 0


def test_cut_loops_with_a_tolerance_closes_near_returns():
    # a finger that lands 1 mm off each time it comes back (the pusher's position control)
    obs = np.array([[0.0, 0.0], [0.02, 0.0], [0.001, 0.0], [0.021, 0.001], [0.04, 0.0]])
    o, _, a = cut_loops(obs, obs, np.arange(4))
    assert len(o) == 5, "exact erasure sees no loop"
    o, _, a = cut_loops(obs, obs, np.arange(4), tolerance=0.005)
    # 0 -> 0.02 -> back near 0 (t=2) -> near 0.02 again (t=3) -> 0.04: the path from t=2 on is kept
    assert o[:, 0].tolist() == [0.001, 0.021, 0.04] and a.tolist() == [2, 3]
    gaps = np.abs(o[:, None] - o[None]).max(-1)[np.triu_indices(len(o), 1)]
    assert np.all(gaps > 0.005), "two kept states are still within the tolerance"


def test_blocked_steps_are_the_distinct_actions_that_changed_nothing():
    obs = np.array([[0.0], [1.0], [1.0], [1.0], [1.0], [2.0], [2.0]])
    o, a = blocked_steps(obs, np.array([5, 3, 3, 4, 1, 0]))
    assert o[:, 0].tolist() == [1.0, 1.0, 2.0] and a.tolist() == [3, 4, 0]
    assert blocked_steps(obs[:2], np.array([5])) == (None, None)


def test_blocked_weight_pushes_a_blocked_action_down_where_it_was_blocked():
    """Data says "go right" (action 2) at x = 0; at x = 1 right was blocked (a wall). Without the
    term the policy generalises "right" to x = 1; with it, right becomes unlikely there only."""
    from fewhug.config import PolicyConfig
    from fewhug.learner.gcsl import GCSLLearner

    probs = {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        space = gym.spaces.Discrete(3)
        policy = GoalConditionedPolicy(1, 1, space, NetworkConfig(hidden_sizes=(32,)))
        learner = GCSLLearner(policy, PolicyConfig(batch_size=32, replay_ratio=32.0, blocked_weight=weight), seed=0)
        buffer = TrajectoryBuffer(100)
        xs = np.array([[0.0], [0.5]], np.float32)
        for _ in range(5):
            buffer.add(Trajectory(xs, xs, np.array([2]), commanded_goal=xs[-1],
                                  blocked_observations=np.array([[1.0]], np.float32), blocked_actions=np.array([2])))
        learner.earn(600)
        learner.train(buffer)
        with torch.no_grad():
            p = torch.softmax(policy(torch.tensor([[0.0], [1.0]]), torch.tensor([[0.5], [0.5]])), -1)[:, 2]
        probs[weight] = p.tolist()
    assert probs[0.0][0] > 0.9 and probs[1.0][0] > 0.9        # the demonstrated move stays likely at x = 0
    assert probs[0.0][1] > 0.5 > 0.2 > probs[1.0][1], probs    # and only the term lowers it at the wall


def test_blocked_weight_needs_discrete_actions():
    from fewhug.config import ConfigError, PolicyConfig
    from fewhug.learner.gcsl import GCSLLearner

    policy = GoalConditionedPolicy(1, 1, gym.spaces.Box(-1, 1, (2,)), NetworkConfig(hidden_sizes=(8,)))
    with pytest.raises(ConfigError, match="blocked_weight"):
        GCSLLearner(policy, PolicyConfig(blocked_weight=1.0))


def test_cut_loops_leaves_a_real_path():
    """Replaying the kept actions in a fresh env visits exactly the kept states, with no repeats."""
    import fewhug.envs.registry as registry

    env = registry.make("four_rooms").unwrapped  # no time limit: a long walk
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=5)
    states, actions = [obs["observation"]], []
    for _ in range(300):                          # a random walk revisits states a lot
        actions.append(int(rng.integers(9)))
        obs, *_ = env.step(actions[-1])
        states.append(obs["observation"])
    o, ag, a = cut_loops(np.asarray(states), np.asarray(states), np.asarray(actions))
    assert len(o) < len(states) / 2 and len(a) == len(o) - 1
    assert len({tuple(np.round(s, 5)) for s in o}) == len(o), "a state is still visited twice"
    obs, _ = env.reset(seed=5)
    for state, action in zip(o[1:], a):
        obs, *_ = env.step(int(action))
        np.testing.assert_allclose(obs["observation"], state, atol=1e-5)


def oracle_1d(states, goal):
    return np.abs(np.asarray(states) - goal)[..., 0]


CLOSE, FAR, GOAL = np.array([0.1]), np.array([0.9]), np.array([0.0])


def labeller(profile, **params):
    return SyntheticLabeller(profile, LabellerConfig(**params), oracle_1d, np.random.default_rng(0),
                             default_wrong_goal=np.array([1.0]))


def test_labeller_profiles():
    assert labeller("perfect").answer(CLOSE, FAR, GOAL) == "left"
    assert labeller("perfect").answer(FAR, CLOSE, GOAL) == "right"
    dk = labeller("dont_know", dont_know_margin=0.25)
    assert dk.answer(np.array([0.5]), np.array([0.6]), GOAL) == "dont_know"
    assert dk.answer(CLOSE, FAR, GOAL) == "left"
    assert labeller("adversarial").answer(CLOSE, FAR, GOAL) == "right"  # answers for goal 1.0
    silent = labeller("silent", silent_after=3)
    assert [silent.answer(CLOSE, FAR, GOAL) for _ in range(5)] == ["left"] * 3 + [None] * 2


@pytest.mark.parametrize("profile,param,expected_wrong", [("flip", {"flip_prob": 0.2}, 0.2),
                                                          ("left_bias", {"left_prob": 0.3}, 0.3)])
def test_labeller_error_rates(profile, param, expected_wrong):
    lab = labeller(profile, **param)
    # FAR on the left: the true answer is "right", so every "left" is wrong
    wrong = np.mean([lab.answer(FAR, CLOSE, GOAL) == "left" for _ in range(4000)])
    assert abs(wrong - expected_wrong) < 0.03


def test_noisy_labeller_errs_more_on_close_pairs():
    lab = labeller("noisy", sigma=0.5)
    near = np.mean([lab.answer(np.array([0.45]), np.array([0.55]), GOAL) == "left" for _ in range(3000)])
    far = np.mean([lab.answer(CLOSE, FAR, GOAL) == "left" for _ in range(3000)])
    assert 0.5 < near < 0.65 and far > 0.8


def test_policy_heads():
    disc = GoalConditionedPolicy(2, 2, gym.spaces.Discrete(9), NetworkConfig(hidden_sizes=(16,)))
    a = disc.act(np.zeros((4, 2)), np.ones((4, 2)))
    assert a.shape == (4,) and a.dtype.kind == "i" and a.max() < 9
    box = gym.spaces.Box(low=np.array([-1.0, 0.0]), high=np.array([1.0, 2.0]))
    cont = GoalConditionedPolicy(2, 2, box, NetworkConfig(hidden_sizes=(16,)))
    a = cont.act(np.zeros((500, 2)), np.ones((500, 2)))
    assert a.shape == (500, 2) and np.all(a >= box.low) and np.all(a <= box.high)
    lp = cont.log_prob(torch.zeros(3, 2), torch.zeros(3, 2), torch.tensor([[0.0, 1.0]] * 3))
    assert torch.isfinite(lp).all()


def test_the_policys_categorical_draws_are_the_distributions_own():
    """The actor samples a categorical without building a torch distribution (a quarter of the cost):
    the draws must be the ones ``Categorical(logits).sample()`` makes from the same random state, for a
    batch and for one row."""
    from torch.distributions import Categorical

    from fewhug.learner.policy import _sample

    logits = torch.randn(64, 9) * 3
    for batch in (logits, logits[:1]):
        torch.manual_seed(7)
        ours = torch.stack([_sample(batch) for _ in range(50)])
        torch.manual_seed(7)
        theirs = torch.stack([Categorical(logits=batch).sample() for _ in range(50)])
        assert ours.shape == theirs.shape == (50, batch.shape[0]) and torch.equal(ours, theirs)
    assert _sample(torch.tensor([0.0, -1e9, -1e9])).item() == 0


def test_the_policys_gaussian_draws_are_the_distributions_own():
    """The Gaussian and mixture heads sample with ``torch.normal`` instead of building ``Normal`` per
    action: from the same random state the actions must be the ones the distributions' own ``sample()``
    gives, squashed into the box."""
    from torch.distributions import Categorical, Normal

    box = gym.spaces.Box(low=np.array([-1.0, 0.0], np.float32), high=np.array([1.0, 2.0], np.float32))
    obs, goal = np.random.default_rng(0).normal(size=(2, 5, 3)).astype(np.float32)
    for components in (1, 3):
        torch.manual_seed(0)
        pi = GoalConditionedPolicy(3, 3, box, NetworkConfig(), mixture_components=components)
        out = pi(torch.as_tensor(obs), torch.as_tensor(goal))
        torch.manual_seed(11)
        ours = pi.act(obs, goal)
        torch.manual_seed(11)
        if components == 1:
            mean, log_std = out.chunk(2, dim=-1)
            u = Normal(mean, log_std.clamp(-5.0, 2.0).exp()).sample()
        else:
            log_w, rest = out[..., :components], out[..., components:]
            mean, log_std = rest.reshape(5, components, -1).chunk(2, dim=-1)
            k = Categorical(logits=log_w).sample()
            u = Normal(mean, log_std.clamp(-5.0, 2.0).exp()).sample()[torch.arange(5), k]
        theirs = (box.low + (np.tanh(u.detach().numpy()) + 1.0) * 0.5 * (box.high - box.low))
        assert ours.shape == (5, 2) and np.allclose(ours, theirs, atol=1e-6)
        assert box.contains(ours[0]) and not np.allclose(ours, pi.act(obs, goal, greedy=True))


def test_grid_and_mixture_heads_pick_one_mode_where_the_gaussian_averages_them():
    """Two equally likely targets for one input (pick this cube or that one): the Gaussian's mean lands
    between them, the grid head's argmax on one of them (within a cell), the mixture's likeliest
    component's mean on one of them.

    Trained at the policy's own learning rate. At 1e-2 (20x it) for 300 steps the mixture failed these
    assertions on 8 of 12 seeds (on 2 one component took both modes, its mean between them); at
    ``PolicyConfig().lr`` for 1000 steps it passed on 20 of 20 seeds, the worst still with 0.44 of mixture
    samples and 0.45 of grid samples near each mode (the assertion asks 0.3) and greedy mixture actions
    within 0.005 of a mode (it asks 0.05)."""
    from fewhug.config import PolicyConfig

    torch.manual_seed(0)
    box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    modes = torch.tensor([[-0.6, -0.5], [0.6, 0.5]])
    obs, goal = torch.zeros(200, 2), torch.zeros(200, 2)
    actions = modes[torch.arange(200) % 2]
    greedy, sampled, pols = {}, {}, {}
    for head, kwargs in {"gaussian": {}, "grid": {"action_bins": 20}, "mixture": {"mixture_components": 3}}.items():
        pol = GoalConditionedPolicy(2, 2, box, NetworkConfig(hidden_sizes=(32,)), **kwargs)
        opt = torch.optim.Adam(pol.parameters(), lr=PolicyConfig().lr)
        for _ in range(1000):
            loss = -pol.log_prob(obs, goal, actions).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        greedy[head] = pol.act(np.zeros((1, 2)), np.zeros((1, 2)), greedy=True)[0]
        sampled[head] = pol.act(np.zeros((400, 2)), np.zeros((400, 2)))
        pols[head] = pol
        assert box.contains(greedy[head]) and all(box.contains(a) for a in sampled[head])
    assert np.abs(greedy["gaussian"]).max() < 0.3  # the Gaussian: between the modes, near neither
    assert min(np.abs(greedy["grid"] - m.numpy()).max() for m in modes) <= 0.05 + 1e-6  # a cell is 0.1 wide
    assert min(np.abs(greedy["mixture"] - m.numpy()).max() for m in modes) <= 0.05  # the modes are 1.2 apart
    # sampled grid actions come from both modes, each within its cell; mixture samples from both, near each
    for head, tol in (("grid", 0.1), ("mixture", 0.1)):
        near = [np.abs(sampled[head] - m.numpy()).max(axis=1) <= tol for m in modes]
        assert near[0].mean() > 0.3 and near[1].mean() > 0.3, head
    # cells round trip: every cell centre falls back in its own cell
    cells = torch.arange(400)
    grid = pols["grid"]
    assert torch.equal(grid._cell(grid._cell_action(cells, jitter=False)), cells)
    assert torch.equal(grid._cell(grid._cell_action(cells, jitter=True)), cells)


def test_grid_head_refuses_more_than_two_dimensions():
    with pytest.raises(ValueError, match="policy.action_bins"):
        GoalConditionedPolicy(2, 2, gym.spaces.Box(-1.0, 1.0, (3,)), NetworkConfig(hidden_sizes=(8,)), action_bins=10)


def test_input_range_rescales_inputs_before_the_first_layer():
    from fewhug.config import ConfigError, TrainConfig, validate
    from fewhug.nets import InputRange, trunk

    torch.manual_seed(0)
    plain, _ = trunk(4, NetworkConfig(hidden_sizes=(8,)))
    torch.manual_seed(0)
    ranged, _ = trunk(4, NetworkConfig(hidden_sizes=(8,), input_range=(0.0, 10.0)))
    assert isinstance(ranged[0], InputRange)
    # no parameters or buffers of its own: same weights (same init stream), same number of tensors
    assert len(ranged.state_dict()) == len(plain.state_dict())
    x = torch.tensor([[0.0, 10.0, 5.0, 2.5]])
    np.testing.assert_allclose(ranged[0](x).numpy(), [[-1.0, 1.0, 0.0, -0.5]])
    # the ranged net on [0, 10] inputs is the plain net on the rescaled inputs
    torch.testing.assert_close(ranged(x), plain((x - 5.0) / 5.0))
    cfg = TrainConfig()
    cfg.policy.net.input_range = (1.0, 1.0)
    with pytest.raises(ConfigError, match="policy.net.input_range"):
        validate(cfg)


def test_coordinate_scale_multiplies_each_state_coordinate_and_the_goals_same_one():
    from fewhug.config import ConfigError, TrainConfig, validate
    from fewhug.nets import CoordinateScale, trunk
    from fewhug.selector.model import GoalSelectorNet

    torch.manual_seed(0)
    plain, _ = trunk(4, NetworkConfig(hidden_sizes=(8,), input_range=(0.0, 10.0)))
    torch.manual_seed(0)
    scaled, _ = trunk(4, NetworkConfig(hidden_sizes=(8,), input_range=(0.0, 10.0), coordinate_scale=(1.0, 3.0)))
    assert isinstance(scaled[1], CoordinateScale)
    assert len(scaled.state_dict()) == len(plain.state_dict())  # checkpoints keep their keys
    x = torch.tensor([[0.0, 10.0, 5.0, 2.5]])  # state (0, 10), goal (5, 2.5)
    np.testing.assert_allclose(scaled[:2](x).numpy(), [[-1.0, 3.0, 0.0, -1.5]])
    torch.testing.assert_close(scaled(x), plain[1:](torch.tensor([[-1.0, 3.0, 0.0, -1.5]])))
    # one number per state coordinate, the goal as wide as the state; vector inputs only
    with pytest.raises(ConfigError, match="policy.net.coordinate_scale has 3 numbers"):
        GoalConditionedPolicy(2, 2, gym.spaces.Discrete(4), NetworkConfig(hidden_sizes=(8,), coordinate_scale=(1,) * 3))
    with pytest.raises(ConfigError, match="states \\(3,\\) and goals \\(1,\\) differ"):
        GoalConditionedPolicy(3, 1, gym.spaces.Discrete(4), NetworkConfig(hidden_sizes=(8,), coordinate_scale=(1, 1)))
    with pytest.raises(ConfigError, match="selector.net.coordinate_scale"):
        GoalSelectorNet(3, NetworkConfig(hidden_sizes=(8,), coordinate_scale=(1, 1)))
    with pytest.raises(ConfigError, match="selector.net.coordinate_scale: .* inputs are images"):
        GoalSelectorNet((64, 64, 3), NetworkConfig(hidden_sizes=(8,), coordinate_scale=(1, 1)))
    with pytest.raises(ConfigError, match="policy.net.coordinate_scale: .* inputs are images"):
        GoalConditionedPolicy((64, 64, 3), (64, 64, 3), gym.spaces.Discrete(4),
                              NetworkConfig(hidden_sizes=(8,), coordinate_scale=(1, 1)))
    cfg = TrainConfig()
    cfg.selector.net.coordinate_scale = (1.0, 0.0)
    with pytest.raises(ConfigError, match="selector.net.coordinate_scale"):
        validate(cfg)


def test_replay_buffer_flat_rows_match_the_stored_trajectories_through_eviction_and_growth():
    """Vector states are written in place into flat arrays (moved down or grown at the end): every sampled
    (s, g, a) must be the stored trajectories' own, with g reached after s, whatever the lengths."""
    rng = np.random.default_rng(0)
    buffer = TrajectoryBuffer(capacity=9)
    for k in range(600):
        n = int(rng.integers(0, 120))  # 0 transitions: not stored
        states = rng.random((n + 1, 3)).astype(np.float32)
        buffer.add(Trajectory(observations=states, achieved_goals=states[:, :2] + 1.0,
                              actions=rng.random((n, 2)).astype(np.float32), commanded_goal=states[-1, :2],
                              env_steps=n))
        if k % 5 or not len(buffer):
            continue
        draw = np.random.default_rng(k)
        obs, goals, actions = buffer.sample_relabelled(50, draw)
        draw = np.random.default_rng(k)  # the same draws, read off the trajectories themselves
        idx = draw.integers(len(buffer), size=50)
        lengths = np.array([len(buffer.trajectories[i]) for i in idx])
        t1 = (draw.random(50) * lengths).astype(np.int64)
        t2 = t1 + 1 + (draw.random(50) * (lengths - t1)).astype(np.int64)
        trajs = [buffer.trajectories[i] for i in idx]
        assert np.array_equal(obs, np.stack([t.observations[a] for t, a in zip(trajs, t1)]))
        assert np.array_equal(goals, np.stack([t.achieved_goals[b] for t, b in zip(trajs, t2)]))
        assert np.array_equal(actions, np.stack([t.actions[a] for t, a in zip(trajs, t1)]))
        every = np.concatenate([t.achieved_goals for t in buffer.trajectories])
        assert buffer.num_states == len(every)
        drawn = buffer.sample_states(len(every), np.random.default_rng(k))
        assert np.array_equal(np.sort(drawn, axis=0), np.sort(every, axis=0))  # all of them, once


def test_stop_at_goal_ends_the_questions_once_exploration_reaches_the_goal():
    """queries.stop_at_goal: questions are due on the schedule until an explored trajectory passes through
    the goal (the env's own success test), then never again; off, they go on."""
    from fewhug.builder import env_info, make_env
    from fewhug.config import QueryConfig, TrainConfig
    from fewhug.selector.loop import SelectorLoop

    def walk(through_goal: bool, goal) -> Trajectory:
        states = np.array([[0.4, -0.4], [0.3, -0.3], goal if through_goal else [0.2, -0.2]], np.float32)
        return Trajectory(observations=states, achieved_goals=states, actions=np.zeros(2, np.int64),
                          commanded_goal=np.asarray(goal, np.float32), env_steps=2)

    for stop in (True, False):
        cfg = TrainConfig(env="four_rooms", queries=QueryConfig(every_episodes=1, stop_at_goal=stop))
        env = make_env(cfg)
        info = env_info(env, cfg.seed)
        loop = SelectorLoop(cfg, info, env.unwrapped, torch.device("cpu"), candidates=TrajectoryBuffer(10))
        loop.observe(walk(False, info.goal))
        assert loop.questions_due() and not loop.goal_reached
        loop.observe(walk(True, info.goal))
        assert loop.goal_reached == stop and loop.questions_due() == (not stop)
        loop.observe(walk(False, info.goal))
        assert loop.questions_due() == (not stop)  # it stays reached
        assert len(loop.draw_candidates(np.random.default_rng(0))) > 0  # breadcrumbs go on


def test_true_goal_once_reached_commands_the_goal_and_keeps_asking():
    """selector.true_goal_once_reached (without stop_at_goal): breadcrumbs until an explored trajectory
    has passed through the goal, then no candidates (the true goal is commanded) while questions go on."""
    from fewhug.builder import env_info, make_env
    from fewhug.config import QueryConfig, SelectorConfig, TrainConfig
    from fewhug.selector.loop import SelectorLoop

    cfg = TrainConfig(env="four_rooms", queries=QueryConfig(every_episodes=1),
                      selector=SelectorConfig(true_goal_once_reached=True))
    env = make_env(cfg)
    info = env_info(env, cfg.seed)
    loop = SelectorLoop(cfg, info, env.unwrapped, torch.device("cpu"), candidates=TrajectoryBuffer(10))
    rng = np.random.default_rng(0)
    near = np.array([[0.4, -0.4], [0.3, -0.3]], np.float32)
    to_goal = np.concatenate([near, info.goal[None].astype(np.float32)])
    for states in (near, to_goal):
        loop.observe(Trajectory(observations=states, achieved_goals=states, actions=np.zeros(len(states) - 1, np.int64),
                                commanded_goal=info.goal.astype(np.float32), env_steps=len(states) - 1))
        assert loop.questions_due()
        assert (len(loop.draw_candidates(rng)) == 0) == (states is to_goal)


def test_the_selectors_store_keeps_the_goal_reached_through_a_restart(tmp_path):
    """A restarted selector has no candidates left to see the goal in: with queries.stop_at_goal the fact
    that exploration reached it is in its SQLite file, or it would start asking again."""
    from fewhug.selector.store import SelectorStore

    store = SelectorStore(tmp_path / "selector.sqlite", keep_versions=2)
    assert not store.goal_reached()
    store.mark_goal_reached()
    store.close()
    reopened = SelectorStore(tmp_path / "selector.sqlite", keep_versions=2)
    assert reopened.goal_reached()
    reopened.close()
    assert not SelectorStore(tmp_path / "other.sqlite", keep_versions=2).goal_reached()


def test_bfloat16_training_learns_what_float32_learns_and_keeps_float32_weights():
    """``policy.precision bfloat16`` runs the trunk's matrix products in bfloat16 (autocast); the weights,
    the Fourier layer and the loss stay float32, so the published policy and acting are unchanged."""
    from fewhug.config import PolicyConfig
    from fewhug.learner.gcsl import GCSLLearner

    xs = np.linspace(-1, 1, 9, dtype=np.float32)[:, None]  # go right along a line: action 1 everywhere
    buffer = TrajectoryBuffer(100)
    for _ in range(5):
        buffer.add(Trajectory(xs, xs, np.ones(8, np.int64), commanded_goal=xs[-1]))
    probs, losses = {}, {}
    for precision in ("float32", "bfloat16"):
        torch.manual_seed(0)
        policy = GoalConditionedPolicy(1, 1, gym.spaces.Discrete(2), NetworkConfig(hidden_sizes=(32, 32)))
        learner = GCSLLearner(policy, PolicyConfig(batch_size=64, lr=1e-3, replay_ratio=64.0, precision=precision))
        start = learner.step(*buffer.sample_relabelled(64, np.random.default_rng(1)))
        learner.earn(200)
        learner.train(buffer)
        losses[precision] = (start, learner.step(*buffer.sample_relabelled(64, np.random.default_rng(2))))
        assert all(p.dtype == torch.float32 for p in policy.parameters())
        with torch.no_grad():
            probs[precision] = torch.softmax(policy(torch.tensor(xs[:-1]), torch.tensor(xs[-1:]).expand(8, 1)), -1)
    for precision, (start, end) in losses.items():
        assert end < 0.2 * start, (precision, losses)
    assert probs["bfloat16"][:, 1].min() > 0.9 and probs["float32"][:, 1].min() > 0.9

    fourier = GoalConditionedPolicy(1, 1, gym.spaces.Discrete(2), NetworkConfig(hidden_sizes=(8,))).body
    x = torch.linspace(-1, 1, 50)[:, None].repeat(1, 2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under_autocast = fourier[0](x)
    assert under_autocast.dtype == torch.float32 and torch.equal(under_autocast, fourier[0](x))
