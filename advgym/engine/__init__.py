"""Running episodes: the environments, the policies, one episode, the parallel rollout engine and its backends.

Modules: envs (the env argument: an id, a factory or an instance), policies (whatever the user calls a policy, as
one picklable obs -> action), episode (one episode from an exact x and seed), rollout (the parallel RolloutEngine),
ray_backend (the same on Ray), episode_log (the resumable, append-only log of outcomes), sampling (the sampler /
evaluator seam every method runs on), replay (re-running one recorded episode), rendering (MuJoCo's off-screen
renderer, checked before use).

May import: advgym.wrappers, advgym.common.
"""
