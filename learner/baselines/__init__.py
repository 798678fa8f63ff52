"""The baselines of the paper's comparison, methods of ``fewhug train`` only (Stable-Baselines3's PPO loop, no
bus): ``ppo_sparse`` and ``ppo_dense`` (``ppo.py``), ``human_preferences`` (its learned reward,
``preferences.py``) and ``ddl`` (its dynamical distance to the labeller's pick, ``ddl.py``); ``ppo.train_ppo``
runs each of them on the same env, budget, evaluation and metrics rows as fewhug."""
