#!/usr/bin/env bash
# The rl-zoo3 runs of docs/results/external-policies.md, trained with rl-zoo3 itself (pip install rl_zoo3==2.9.2),
# seed 0, with the hyperparameters beside this script (rl-zoo3's own MuJoCo defaults, under the -v5 ids).
# Each run was stopped with Ctrl-C (rl-zoo3 saves the model and vecnormalize.pkl when interrupted) at the
# step count docs/results/external-policies.md gives; the committed folders are those saves.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
logs="${1:-$here/logs}"
# (b) PPO on Humanoid-v5 with VecNormalize (normalize: true).
nice -n 10 python -m rl_zoo3.train --algo ppo --env Humanoid-v5 --conf-file "$here/hyperparams.yml" -n 200000 \
    --seed 0 --eval-freq -1 --num-threads 1 -f "$logs"
# (c) SAC on Hopper-v5.
nice -n 10 python -m rl_zoo3.train --algo sac --env Hopper-v5 --conf-file "$here/sac.yml" -n 30000 \
    --seed 0 --eval-freq -1 --num-threads 1 -f "$logs"
