# Fewer labels for the same reach: `fewhug train --config deploy/few_labels.yaml` (or `fewhug run`; flags
# still win). Four rooms, on 31 seeds no other benchmark used (bench/results/README.md, "The label
# budget"): 31/31 reached 0.9 within 100k env steps, median 56-60 labels to it; the global defaults (every
# 20 episodes, on seeds 100-109) needed median 168, worst 272, for the same reach. Four rooms' preset is
# this schedule (fewhug/config.py); on the other envs it was not measured.
queries:
  every_episodes: 40            # ask half as often as the default 20
  stop_at_goal: true            # no more questions once an explored trajectory reached the goal (success test)
selector:
  true_goal_once_reached: true  # then command the true goal: the policy holds what exploration found
  score_scale: rank             # the breadcrumb softmax over ranks: an outlying f cannot flatten the draw
