#!/usr/bin/env bash
# The README's results tables (Tables 5.1/5.2 for every scenario): train, evaluate, report.
#
#   scripts/results_tables.sh [--from-scratch] [3d|2d|all]
#     env: OUT (runs/results, from scratch runs/results_scratch), SEEDS="0", WORKERS=1,
#          S3D / S2D: the scenarios (default all four each), BIN=.venv/bin (its python runs
#          `-m training.cli`, so the checkout's code is what trains),
#          from scratch also A3D="ppo sac ddpg td3" / A2D="ppo d3qn per": the algorithms
#
# Every run: 1000 training episodes (the thesis' budget), then 1000 held-out episodes
# (seeds 1,000,000+, kfrl-eval, deterministic policy), one torch thread per run. Resumable per
# row: a finished and evaluated run is skipped (kfrl-sweep); delete a run directory to train that
# row again, e.g. the off-policy rows after their defaults changed:
#   rm -r runs/results_scratch/3d-*_{sac,td3,ddpg}_kf_s*
#   A3D="sac td3 ddpg" scripts/results_tables.sh --from-scratch 3d
#
# The warm-start campaign (no flag; docs/training.md, "The results campaign", says why):
#   3D SAC / DDPG / PPO and 2D PPO: DAgger warm start from the scripted oracle (300k env steps),
#     64x64 networks, pendulum-EKF observation where the gates swing in 3D; SAC and DDPG then
#     hold the actor for 10k steps while the critic learns and keep a behaviour-cloning term
#     (weight 1000 for SAC, 100 for DDPG).
#   2D D3QN and PER: DAgger warm start through DQfD's large-margin loss (kept during RL), 64x64,
#     2 % exploration. 2D uses the constant-velocity KF (no z to identify a swing in).
# --from-scratch: no oracle, no demonstrations; every row is `kfrl-train --hparams protocol`
#   (training.algos.hparams.protocol_hparams: PPO, SAC, TD3 and DDPG in 3D, PPO, D3QN and PER in
#   2D), each set's own copies, shaping and tracker. kfrl-report puts the warm-start campaign's success and held-out success beside
#   each row (docs/results_warm_start.csv, the tables of docs/results.md).
set -euo pipefail
cd "$(dirname "$0")/.."
SCRATCH=0
if [[ ${1:-} == --from-scratch ]]; then SCRATCH=1; shift; fi
WHAT=${1:-all}
if [[ $SCRATCH == 1 ]]; then OUT=${OUT:-runs/results_scratch}; else OUT=${OUT:-runs/results}; fi
SEEDS=${SEEDS:-0}
WORKERS=${WORKERS:-1}
BIN=${BIN:-.venv/bin}
EPISODES=1000
HELD_OUT=1000
S3D=${S3D:-"3d-FSP_SG-continuous 3d-FSP_DG-continuous 3d-RSP_SG-continuous 3d-RSP_DG-continuous"}
S2D=${S2D:-"2d-FSP_SG-discrete 2d-FSP_DG-discrete 2d-RSP_SG-discrete 2d-RSP_DG-discrete"}

sweep() {  # algo scenarios n_envs (0: the hparams set's) train-args
  "$BIN/python" -m training.cli sweep --algos "$1" --scenarios $2 --seeds $SEEDS \
    --episodes $EPISODES --n-envs "$3" --eval-episodes $HELD_OUT --out "$OUT" \
    --workers "$WORKERS" --train-args="$4"
}

if [[ $SCRATCH == 1 ]]; then
  PROTOCOL="--hparams protocol --no-tensorboard"
  if [[ $WHAT == 3d || $WHAT == all ]]; then
    for algo in ${A3D:-ppo sac ddpg td3}; do sweep "$algo" "$S3D" 0 "$PROTOCOL"; done
  fi
  if [[ $WHAT == 2d || $WHAT == all ]]; then
    for algo in ${A2D:-ppo d3qn per}; do sweep "$algo" "$S2D" 0 "$PROTOCOL"; done
  fi
  "$BIN/python" -m training.cli report "$OUT" --out "$OUT/report" \
    --beside docs/results_warm_start.csv --beside-label "warm start"
  exit 0
fi

WARM2D="--hparams thesis --net-arch 64 64 --dagger-steps 300000 --no-tensorboard"
WARM="$WARM2D --tracker-kind pendulum_ekf"
OFF_POLICY="--actor-warmup-steps 10000 --hparam learning_rate=3e-4 learning_starts=0
  gradient_steps=2 batch_size=256 buffer_size=300000"
PPO_HP="--hparam n_steps=256 batch_size=1024 n_epochs=10 learning_rate=1e-4 clip_range=0.1
  gae_lambda=0.95 ent_coef=0.0 target_kl=0.02 clip_range_vf=null 'policy_kwargs={\"log_std_init\":-1.5}'"
DQN_HP="--hparam batch_size=64 learning_starts=0 exploration_initial_eps=0.02
  exploration_final_eps=0.02"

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
"$BIN/python" -m training.cli report "$OUT" --out "$OUT/report"
