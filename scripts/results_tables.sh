#!/usr/bin/env bash
# The README's results tables (Tables 5.1/5.2 for every scenario): train, evaluate, report.
#
#   scripts/results_tables.sh [3d|2d|all]      (env: OUT=runs/results SEEDS="0" WORKERS=1,
#                                               S3D / S2D: the scenarios, default all four)
#
# Every run: 1000 training episodes (the thesis' budget), then 1000 held-out episodes
# (seeds 1,000,000+, kfrl-eval, deterministic policy), one torch thread per run. Resumable:
# finished and evaluated runs are skipped (kfrl-sweep). The recipes (docs/training.md says why):
#   3D SAC / DDPG / PPO and 2D PPO: DAgger warm start from the scripted oracle (300k env steps),
#     64x64 networks, pendulum-EKF observation where the gates swing in 3D; SAC and DDPG then
#     hold the actor for 10k steps while the critic learns and keep a behaviour-cloning term
#     (weight 1000 for SAC, 100 for DDPG).
#   2D D3QN and PER: DAgger warm start through DQfD's large-margin loss (kept during RL), 64x64,
#     2 % exploration. 2D uses the constant-velocity KF (no z to identify a swing in).
set -euo pipefail
cd "$(dirname "$0")/.."
WHAT=${1:-all}
OUT=${OUT:-runs/results}
SEEDS=${SEEDS:-0}
WORKERS=${WORKERS:-1}
BIN=${BIN:-.venv/bin}
EPISODES=1000
HELD_OUT=1000

WARM2D="--hparams thesis --net-arch 64 64 --dagger-steps 300000 --no-tensorboard"
WARM="$WARM2D --tracker-kind pendulum_ekf"
OFF_POLICY="--actor-warmup-steps 10000 --hparam learning_rate=3e-4 learning_starts=0
  gradient_steps=2 batch_size=256 buffer_size=300000"
PPO_HP="--hparam n_steps=256 batch_size=1024 n_epochs=10 learning_rate=1e-4 clip_range=0.1
  gae_lambda=0.95 ent_coef=0.0 target_kl=0.02 clip_range_vf=null 'policy_kwargs={\"log_std_init\":-1.5}'"
DQN_HP="--hparam batch_size=64 learning_starts=0 exploration_initial_eps=0.02
  exploration_final_eps=0.02"
S3D=${S3D:-"3d-FSP_SG-continuous 3d-FSP_DG-continuous 3d-RSP_SG-continuous 3d-RSP_DG-continuous"}
S2D=${S2D:-"2d-FSP_SG-discrete 2d-FSP_DG-discrete 2d-RSP_SG-discrete 2d-RSP_DG-discrete"}

sweep() {  # algo scenarios n_envs train-args
  "$BIN/kfrl-sweep" --algos "$1" --scenarios $2 --seeds $SEEDS --episodes $EPISODES \
    --n-envs "$3" --eval-episodes $HELD_OUT --out "$OUT" --workers "$WORKERS" --train-args="$4"
}

if [[ $WHAT == 3d || $WHAT == all ]]; then
  sweep ppo "$S3D" 16 "$WARM $PPO_HP"
  sweep sac "$S3D" 8 "$WARM --bc-weight 1000 $OFF_POLICY ent_coef=0.0005"
  sweep ddpg "$S3D" 8 "$WARM --bc-weight 100 $OFF_POLICY"
fi
if [[ $WHAT == 2d || $WHAT == all ]]; then
  sweep ppo "$S2D" 16 "$WARM2D $PPO_HP"
  sweep d3qn "$S2D" 4 "$WARM2D $DQN_HP"
  sweep per "$S2D" 4 "$WARM2D $DQN_HP"
fi
"$BIN/kfrl-report" "$OUT" --out "$OUT/report"
