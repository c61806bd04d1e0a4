#!/usr/bin/env bash
# CI gate: pick the checkpoint to deploy with `torchrl-aops select` and fail the
# job when its posterior mean return is below FAIL_BELOW, or, with MUST_BEAT set,
# when no checkpoint beats MUST_BEAT with probability CONFIDENCE (default 0.95).
#
# Usage (from the repository root, after `python examples/select_after_training.py`):
#   bash examples/ci/evaluate.sh
#   FAIL_BELOW=80 BUDGET=20 bash examples/ci/evaluate.sh
#   MUST_BEAT=60 CONFIDENCE=0.9 DEPLOY=lcb bash examples/ci/evaluate.sh
#   CHECKPOINT_DIR=ckpts DATASET=data POLICY_FACTORY=my_pkg.policies:make_policy \
#       ENV_NAME=gymnasium:CartPole-v1 bash examples/ci/evaluate.sh
#
# Exit code: that of `torchrl-aops select`: 0 pass, 1 below FAIL_BELOW (the gate),
# 2 bad input (arguments, files, env), 3 internal error (a bug), 4 none qualifies
# (MUST_BEAT), 127 command not found (activate the project's virtual environment:
# `source .venv/bin/activate`).
# The recommended checkpoint's path is printed on stdout; OUT holds
# report.json and report.png. On GitHub Actions (GITHUB_STEP_SUMMARY set) `select`
# appends the decision and the top candidates as markdown to the job's summary page. A rerun with the same OUT resumes the recorded
# run (and adds new checkpoints as candidates); delete OUT to start over.
set -uo pipefail

EXAMPLES_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
RUN_DIR="${RUN_DIR:-runs/select_after_training}"        # what select_after_training.py writes
CHECKPOINT_DIR="${CHECKPOINT_DIR:-$RUN_DIR/checkpoints}"
DATASET="${DATASET:-$RUN_DIR/dataset}"
POLICY_FACTORY="${POLICY_FACTORY:-policies:make_policy}" # examples/policies.py
ENV_NAME="${ENV_NAME:-gymnasium:CartPole-v1}"
OUT="${OUT:-$RUN_DIR/ci-gate}"
BUDGET="${BUDGET:-12}"
FAIL_BELOW="${FAIL_BELOW:-50}"       # discounted return (gamma 0.99); CartPole's maximum is ~100
GAMMA="${GAMMA:-0.99}"
MAX_STEPS="${MAX_STEPS:-200}"
NUM_STATES="${NUM_STATES:-300}"
FQE_STEPS="${FQE_STEPS:-600}"
DEPLOY="${DEPLOY:-mean}"             # mean (the paper's) or lcb (a cautious pick)
MUST_BEAT="${MUST_BEAT:-}"           # empty: no bar
CONFIDENCE="${CONFIDENCE:-0.95}"
TORCHRL_AOPS="${TORCHRL_AOPS:-torchrl-aops}"

# The policy factory must be importable: put examples/ on the path.
export PYTHONPATH="$EXAMPLES_DIR${PYTHONPATH:+:$PYTHONPATH}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"

resume=()
if [[ -f "$OUT/state.db" || -f "$OUT/state.json" ]]; then
    resume=(--resume)
fi
bar=()
if [[ -n "$MUST_BEAT" ]]; then
    bar=(--must-beat "$MUST_BEAT" --confidence "$CONFIDENCE")
fi

"$TORCHRL_AOPS" select "$CHECKPOINT_DIR" \
    --policy-factory "$POLICY_FACTORY" \
    --env "$ENV_NAME" \
    --dataset "$DATASET" \
    --budget "$BUDGET" \
    --out "$OUT" \
    --gamma "$GAMMA" \
    --max-steps "$MAX_STEPS" \
    --num-states "$NUM_STATES" \
    --fqe-option "num_steps=$FQE_STEPS" \
    --fqe-option "hidden_sizes=[64]" \
    --fqe-option "num_bootstrap=3" \
    --fqe-option "lstd_every=100" \
    --fqe-option "min_steps=$((FQE_STEPS / 3))" \
    --fail-below "$FAIL_BELOW" \
    --deploy "$DEPLOY" \
    --no-progress \
    "${bar[@]}" "${resume[@]}"
status=$?

case $status in
    0) echo "evaluate.sh: PASS (report: $OUT/report.json)" >&2 ;;
    1) echo "evaluate.sh: FAIL, the recommended checkpoint is below $FAIL_BELOW (report: $OUT/report.json)" >&2 ;;
    2) echo "evaluate.sh: ERROR, bad input (see the Error: line above); no gate was evaluated" >&2 ;;
    4) echo "evaluate.sh: FAIL, no checkpoint beats $MUST_BEAT with probability $CONFIDENCE (report: $OUT/report.json)" >&2 ;;
    3) echo "evaluate.sh: ERROR, torchrl-aops crashed (rerun with TORCHRL_AOPS_DEBUG=1); no gate was evaluated" >&2 ;;
    127) echo "evaluate.sh: ERROR, $TORCHRL_AOPS not found; activate the virtual environment (source .venv/bin/activate)" >&2 ;;
    *) echo "evaluate.sh: ERROR (exit $status); no gate was evaluated" >&2 ;;
esac
exit $status
