# Gate a merge on the quality of the checkpoint A-OPS would deploy.
#
# Copy to .github/workflows/aops-gate.yml. This demo trains the checkpoints in
# the job itself (examples/select_after_training.py, ~30 s on a runner); in a
# real project, download them (and the offline dataset) from your training
# run's artifacts or bucket instead, and point CHECKPOINT_DIR / DATASET /
# POLICY_FACTORY at them.
name: aops-gate

on:
  pull_request:
  workflow_dispatch:
    inputs:
      fail_below:
        description: "Minimum posterior mean (discounted) return of the recommended checkpoint"
        default: "50"
      budget:
        description: "Online evaluation episodes"
        default: "12"
      must_beat:
        description: "Deploy only a checkpoint that beats this value (empty: no bar)"
        default: ""

jobs:
  select-checkpoint:
    runs-on: ubuntu-latest
    timeout-minutes: 20
    env:
      OMP_NUM_THREADS: "1"
      OPENBLAS_NUM_THREADS: "1"
      RUN_DIR: runs/select_after_training
      FAIL_BELOW: ${{ github.event.inputs.fail_below || '50' }}
      BUDGET: ${{ github.event.inputs.budget || '12' }}
      MUST_BEAT: ${{ github.event.inputs.must_beat || '' }}
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip

      - name: Install (CPU torch build first, so pip does not pull the CUDA wheels)
        run: |
          python -m pip install --upgrade pip
          pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
          pip install -e ".[all]"

      - name: Train and write checkpoints + offline dataset
        run: python examples/select_after_training.py --run-dir "$RUN_DIR"

      # Fails the job below FAIL_BELOW (exit 1) or when no checkpoint beats MUST_BEAT
      # (exit 4). `select` writes the decision and the top candidates to the job's summary
      # page itself, pass or fail: GitHub sets $GITHUB_STEP_SUMMARY, and the markdown lands
      # there (the same text as `torchrl-aops report OUT --format markdown`).
      - name: A-OPS gate
        run: bash examples/ci/evaluate.sh

      - name: Upload the selection report
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: aops-report
          path: |
            ${{ env.RUN_DIR }}/ci-gate/report.json
            ${{ env.RUN_DIR }}/ci-gate/report.png
          if-no-files-found: warn
