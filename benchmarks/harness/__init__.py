"""What the benchmark scripts share; each script at ``benchmarks/`` top level makes one table.

* ``agents`` — the domains and agents (policy files, θ, training data, pool sizes), paths.
* ``outcome_pool`` — outcome pools: N stored episodes of one agent from P_X, replayed by lookup.
* ``pool_builder`` — builds and verifies them (``python benchmarks/build_pool.py``).
* ``pool_components`` — the P_X component each pool entry came from.
* ``agent_pools`` — each agent with its pool, its training data and the AVF fitted on it.
* ``pool_stats`` — exact pool quantities (search costs, ratios) and their bootstrap ranges.
* ``search_costs`` — the adversaries' failure search on a pool.
* ``curves`` — the estimators' P(p̂ ∉ (p/ρ, ρp)) against T on a pool, and the episodes to 95 %.
* ``designs`` — the adaptive estimator's designs replayed on a pool.
* ``sequences`` — one anytime-valid trial's scaled outcomes on a pool.
* ``bench_models`` — the small models and rows of the rollout and Ray benchmarks.

Scripts put ``benchmarks/`` on ``sys.path`` and import ``harness.<module>``; the harness imports
advgym, never a script.
"""
