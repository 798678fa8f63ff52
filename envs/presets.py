"""Each env's preset: the config values its runs start from, registered with the env (``registry.register_env(...,
preset=...)``) and applied over the dataclass defaults by ``fewhug.config.defaults_for`` (the first of its layers).

They start from paper Table B.1 and the reference code's schedule. Each opens with one line of why and the
benchmark that set it; the comments inside say what each value fixed, as measured (bench/results/README.md has
the runs). Plain data, no imports: every process reads its run's preset (the router and the recorder too), and
the env modules import their simulators.
"""

from __future__ import annotations

from typing import Any

# Block stacking's schedule, shared by its state and image presets.
# The staged distance (A.2) needs many comparisons and a sharp choice: breadcrumb softmax at T = 0.3 (as the
# maze), 50 selector steps after each round of 4 pairs every 5 episodes of 10 steps. At the global defaults
# (T = 1, every 20 episodes) the breadcrumbs ranked 0.26-0.33 by the oracle (0.5 = chance) and the frontier
# was one cube at 7k env steps (bench/results/README.md).
# The true goal commanded in 1 of 5 episodes: the policy then gathers data where it is evaluated (fewhug seed 0
# with the mixture head: 0.9 at 4k env steps; without: a full tower visited at 14k, never consolidated in 17k).
_STACKING_SELECTOR = {"temperature": 0.3, "steps_per_round": 50, "true_goal_prob": 0.2}
_STACKING_QUERIES = {"last_steps": 8, "every_episodes": 5}  # paper Table B.1: label from the last 8 steps
# T = 10 primitives, 6 solve it: the go phase is capped at 7 so that every episode ends with at least 3
# random primitives aimed at the cubes (uniform table points almost never touch one; the go phase rarely
# reaches its breadcrumb exactly); a sticky random primitive would put a picked cube straight back.
# Measured (seed 2, oracle): 0.9 at 6k env steps, against never in 30k with uniform random primitives and a
# go phase of the whole episode (bench/results/README.md).
# Greedy Gaussian actions averaged two modes ("pick green next" or "pick blue next"): a point between two
# cubes, where there is nothing. A mixture's likeliest component picks one (gcsl seed 1: 0.9 at 2k env steps
# with 5 components, never in 30k with one Gaussian; bench/results/README.md).
_STACKING_POLICY = {"mixture_components": 5}
_STACKING_EXPLORATION = {"sticky_prob": 0.0, "horizon_start": 7, "horizon_growth": 0, "random_actions": "env"}
# Bandu's state: tool x, y, then x, y, z of the cylinder, prism, block and star, then holding (envs/bandu.py)
_BANDU_SCALE = (1.0, 1.0) + (1.0, 1.0, 5.0) * 4 + (1.0,)
# The divider envs' schedule (envs/divider.py: a stepping tool, T = 70-90 steps, one gap to get through).
# Replay ratio 50, not 150: 2.7x the env steps/s on this CPU (block_stacking_divider oracle seed 0: 1.0 at 65k).
# The true goal in 1 of 5 episodes (block stacking's); a softmax over ranks; one state of each pair drawn as a
# breadcrumb would be, 4 pairs every 5 episodes. block_stacking_divider fewhug seed 0, 150k-env-step probes:
# with uniform pairs the frontier stalled with the second cube in the air (2.70 at 80k env steps, whether
# T = 0.1 or 0.3, 1,200 labels; every 20 episodes, z-scores: 3.17 from 30k on, first cube placed); with
# breadcrumb pairs, two cubes placed by 40k.
_DIVIDER_REPLAY_RATIO = 50.0
_DIVIDER_SELECTOR = {"score_scale": "rank", "true_goal_prob": 0.2, "steps_per_round": 50}
_DIVIDER_QUERIES = {"every_episodes": 5, "pair_choice": "breadcrumb"}
_DIVIDER_EXPLORE_STEPS = 30

#: fewer labels: every 40 episodes, none past the goal, ranks (bench/results/label_budget_rank_21seeds.json)
FOUR_ROOMS: dict[str, Any] = {
    # the label budget (bench/results/README.md, "The label budget"): ask every 40 episodes, not 20; stop
    # asking once an explored trajectory reached the goal and command the goal from then on; the breadcrumb
    # softmax over ranks. 21/21 seeds no other benchmark used reached 0.9 within 100k env steps with median
    # 60 labels (worst 140); the global defaults: 10/10, median 168 labels, worst 272 (seeds 100-109)
    "selector": {"true_goal_once_reached": True, "score_scale": "rank"},
    "queries": {"every_episodes": 40, "stop_at_goal": True},
}

#: 3M steps, cells rescaled, a sharper softmax for dead ends (bench/results/maze.json, maze_fewhug_T1.json)
MAZE: dict[str, Any] = {
    "budget_steps": 3_000_000,
    "eval_every_steps": 20_000,
    # positions are in cell units, [0, 10]: rescale them to [-1, 1] for both networks
    "policy": {"replay_ratio": 20.0, "buffer_trajectories": 3000, "net": {"input_range": (0.0, 10.0)}},
    # a sharper breadcrumb softmax: the frontier has dead-end branches, and T=1 spread the
    # breadcrumbs over them (median 660k env steps to 0.9 at T=1, 260k at 0.3; bench/results)
    "selector": {"temperature": 0.3, "net": {"input_range": (0.0, 10.0)}},
    "exploration": {
        "explore_steps": 50,
        "sticky_prob": 0.9,
        "horizon_start": 50,
        "horizon_growth": 25,
        "horizon_every": 100,
        "stuck_steps": 10,
    },
    "queries": {"every_episodes": 10, "pairs_per_round": 4, "last_steps": 50},
}

#: conv encoders, no Fourier layer, a CPU-sized replay ratio (bench/results/four_rooms_image.json)
# four rooms seen through 64x64 images (envs/four_rooms.py): a conv encoder in both networks,
# no Fourier layer on the image features, and a replay ratio a CPU can afford
FOUR_ROOMS_IMAGE: dict[str, Any] = {
    # fewhug reached 0.9 at 67.5k, 60k and 35k env steps (bench/results/four_rooms_image.json)
    "budget_steps": 100_000,
    "policy": {"replay_ratio": 40.0, "buffer_trajectories": 1500,
               "net": {"hidden_sizes": (256, 256), "fourier_features": False}},
    "selector": {"steps_per_round": 50,
                 "net": {"hidden_sizes": (128, 128), "fourier_features": False}},
    # mean |pixel difference| 0.003 is a displacement of about 0.04 (one step, 0.05, is > 0.0034)
    "exploration": {"reach_pixel_threshold": 0.003},
}

#: metres rescaled, T = 0.3, asked every 5 episodes, L2 breadcrumbs (bench/results/pusher_walls.json)
PUSHER_WALLS: dict[str, Any] = {
    # oracle and fewhug reached 0.9 by 145k and 135k env steps in every seed (bench/results/pusher_walls.json)
    "budget_steps": 200_000,
    "eval_every_steps": 5_000,
    # positions are metres in [-0.3, 0.3] (finger xy, puck xy): rescale them to [-1, 1]
    "policy": {"net": {"input_range": (-0.3, 0.3)}},
    # fewhug seed 0 (session 8): T = 1 and 4 pairs every 20 episodes guided little (breadcrumb oracle rank
    # 0.31-0.44, 0.5 = chance; success 0 at 110k, cut); T = 0.3 and 4 pairs every 5: rank 0.13-0.30, frontier
    # at the goal by 55k, 1.0 first at 100k env steps (788 labels), unsteady, 1.0 at 150k and 155k. One seed.
    "selector": {"temperature": 0.3, "net": {"input_range": (-0.3, 0.3)}},
    "queries": {"every_episodes": 5},
    # success looks at the puck only, so a breadcrumb (a full state) is reached by L2 instead
    # loop_tolerance: the position-controlled finger lands up to ~2 mm off each commanded cell, so exact
    # loop erasure kept 141-151 of 151 random-walk states (8 walks); within a quarter of a step (5 mm), 18-54
    "exploration": {"reach_epsilon": 0.04, "explore_steps": 30, "horizon_start": 50,
                    "horizon_growth": 25, "horizon_every": 100, "loop_tolerance": 0.005},
}

#: sharp, frequent comparisons, a mixture head, primitives at cubes (bench/results/block_stacking.json)
BLOCK_STACKING: dict[str, Any] = {
    # every method reached 0.9 by 9k env steps in every seed (bench/results/block_stacking.json)
    "budget_steps": 30_000,
    "eval_every_steps": 1_000,
    # positions are metres, |x|, |y| <= 0.24, z in [0, 0.2]; the holding bit becomes 4
    "policy": {**_STACKING_POLICY, "net": {"input_range": (-0.25, 0.25)}},
    "selector": {**_STACKING_SELECTOR, "net": {"input_range": (-0.25, 0.25)}},
    "exploration": _STACKING_EXPLORATION,
    "queries": _STACKING_QUERIES,
}

#: block_stacking's schedule, four_rooms_image's networks; not tuned on pixels (no benchmark)
# block stacking seen through 64x64 synthetic views (envs/block_stacking.py): as four_rooms_image, a
# conv encoder in both networks, no Fourier layer and a CPU-sized replay ratio (no input_range: the
# networks see image features, not metres); the schedule (exploration, queries, temperature) as
# block_stacking (not measured from pixels)
BLOCK_STACKING_IMAGE: dict[str, Any] = {
    "budget_steps": 100_000,
    "eval_every_steps": 1_000,
    # ~11 images of 12 KB per trajectory: 4000 trajectories are ~0.5 GB of pixels
    "policy": {**_STACKING_POLICY, "replay_ratio": 40.0, "buffer_trajectories": 4000,
               "net": {"hidden_sizes": (256, 256), "fourier_features": False}},
    "selector": {**_STACKING_SELECTOR, "net": {"hidden_sizes": (128, 128), "fourier_features": False}},
    # mean |pixel difference| 4e-4 is one cube moved ~6.5 mm (1 cm gives >= 6.1e-4) or the tool ~8 mm
    "exploration": {**_STACKING_EXPLORATION, "reach_pixel_threshold": 4e-4},
    "queries": _STACKING_QUERIES,
}

#: the divider schedule, T = 0.1, L2 breadcrumbs (bench/results/block_stacking_divider*.json)
# block stacking with a stepping tool and a divider (envs/block_stacking_divider.py): 10 discrete actions,
# T = 70, the shortest solution 50 steps through the divider's gap
BLOCK_STACKING_DIVIDER: dict[str, Any] = {
    # fewhug reached 0.9 at 135k, 230k, 250k env steps (seeds 0-2), the oracle by 80k, gcsl never in 200k
    # (bench/results/block_stacking_divider*.json; the 3-seed table ran at 200k)
    "budget_steps": 400_000,
    "eval_every_steps": 5_000,
    "policy": {"replay_ratio": _DIVIDER_REPLAY_RATIO, "net": {"input_range": (-0.25, 0.25)}},
    "selector": {**_DIVIDER_SELECTOR, "temperature": 0.1, "net": {"input_range": (-0.25, 0.25)}},
    "queries": _DIVIDER_QUERIES,
    # success looks at the cubes only, so a breadcrumb (a full state, the tool included) is reached by L2:
    # two jittered starts put one lattice cell ~0.023 apart, a neighbouring cell >= 0.03. With the success
    # test the tool's place was ignored and oracle seed 0 stalled with the tool above the last cube
    # (frontier 0.54 from 35k to 100k env steps, success 0.0)
    "exploration": {"reach_epsilon": 0.04, "explore_steps": _DIVIDER_EXPLORE_STEPS},
}

#: block stacking's recipe, the objects' heights weighed 5x (bench/results/bandu.json)
BANDU: dict[str, Any] = {
    "budget_steps": 30_000,
    "eval_every_steps": 1_000,
    # block stacking's recipe (mixture head, the true goal in 1 of 5 episodes, random primitives aimed at the
    # objects, go phase capped at 9 of 12, T = 0.3, 4 pairs every 5 episodes), and the objects' heights
    # weighed 5x (_BANDU_SCALE): with the recipe alone the greedy policy built the castle in the wrong order
    # (oracle seed 0: no object in order by 21k env steps; wrong-order states match the castle in x, y and
    # differ by 3-4 cm in z, 0.12-0.16 after input_range); with the heights weighed 5x, 1.0 at 6k
    "policy": {**_STACKING_POLICY, "net": {"input_range": (-0.25, 0.25), "coordinate_scale": _BANDU_SCALE}},
    "selector": {**_STACKING_SELECTOR, "net": {"input_range": (-0.25, 0.25), "coordinate_scale": _BANDU_SCALE}},
    # T = 12 primitives (8 solve it); no sticky random primitive (it would put a picked object straight back)
    "exploration": {**_STACKING_EXPLORATION, "horizon_start": 9},
    "queries": _STACKING_QUERIES,
}

#: divider schedule, heights 5x, T = 0.03 (bench/results/bandu_divider_fewhug_T003_seed0.json)
# Bandu with a stepping tool and a divider (envs/bandu_divider.py): 10 discrete actions, T = 90, the
# shortest solution 67 steps through the divider's gap
BANDU_DIVIDER: dict[str, Any] = {
    # the oracle reached 0.9 at 445k, 255k, 195k env steps (seeds 0-2), gcsl never in 400k-600k, fewhug
    # at 625k, 545k, 585k (bench/results/bandu_divider*.json)
    "budget_steps": 800_000,
    "eval_every_steps": 5_000,
    # the divider schedule, and bandu's heights weighed 5x in both networks
    "policy": {"replay_ratio": _DIVIDER_REPLAY_RATIO,
               "net": {"input_range": (-0.25, 0.25), "coordinate_scale": _BANDU_SCALE}},
    # and, once exploration has built the castle, its goal commanded and no more questions (four rooms'
    # choice): without, oracle seed 0 built it by 145k env steps and its policy was at 0.2-0.6 from 225k
    # to 400k (bench/results/bandu_divider_seed0.json). T = 0.03, not block stacking's 0.1: fewhug seed 0
    # at 0.1 got no closer than 0.17 in 600k env steps (success 0.0); at 0.03 it built the castle at ~540k
    # and was at 0.8 at 600k (bench/results/bandu_divider_fewhug_T003_seed0.json)
    "selector": {**_DIVIDER_SELECTOR, "temperature": 0.03, "true_goal_once_reached": True,
                 "net": {"input_range": (-0.25, 0.25), "coordinate_scale": _BANDU_SCALE}},
    "queries": {**_DIVIDER_QUERIES, "stop_at_goal": True},
    # a breadcrumb is reached by L2 over the whole state: on the 0.034 lattice, two jittered starts put one
    # configuration 0.025 apart (median; 83 % under 0.03), one step of the tool >= 0.03 in 96 % (sampled)
    "exploration": {"reach_epsilon": 0.03, "explore_steps": _DIVIDER_EXPLORE_STEPS},
}

#: 1M steps, rescaled, sticky random actions, long BC (bench/results/kitchen_exploration.json, demos_kitchen.json)
KITCHEN: dict[str, Any] = {
    "budget_steps": 1_000_000,
    "eval_every_steps": 10_000,
    # states are kitchen-frame metres and radians (hand x, y, z, yaw, gripper, three door joints),
    # all within about [-1.6, 1.6] (the microwave down to -2.1 if flung wide open): rescale to [-1, 1]
    "policy": {"net": {"input_range": (-1.6, 1.6)}},
    "selector": {"net": {"input_range": (-1.6, 1.6)}},
    # success looks at the doors only, so a breadcrumb (a full state) is reached by L2 instead;
    # reference code: sticky random actions with probability 0.2; T = 200 (~165 scripted steps)
    "exploration": {"reach_epsilon": 0.06, "sticky_prob": 0.2, "explore_steps": 30, "horizon_start": 50,
                    "horizon_growth": 25, "horizon_every": 100},
    "queries": {"last_steps": 20},  # reference: label from the last 20 steps
    # behaviour cloning (when demos are asked for) must resolve centimetres over ~165 steps: on 20
    # demos, 2000 steps gave 0.0 success, 20000 gave 0.4; on 50 demos 20000 gave 1.0 (seed 0;
    # bench/results/README.md)
    "demos": {"pretrain_steps": 20_000},
}
