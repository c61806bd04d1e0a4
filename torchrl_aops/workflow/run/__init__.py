"""One selection run, end to end: its inputs, its steps, its selector, its report.

- :mod:`~torchrl_aops.workflow.run.steps`: :class:`SelectionRun` (`prepare()`,
  `offline()`, `online()`, `finish()`, its state on the object) and
  :class:`SelectionResult`;
- :mod:`~torchrl_aops.workflow.run.front`: :func:`select_checkpoints`, the same run in
  one call, and :func:`load_selector`;
- the deploy rule's decision is the selection wing's,
  :func:`~torchrl_aops.selection.posterior.deploy_decision` (beside `DeployDecision`);
- :mod:`~torchrl_aops.workflow.run.rewrite`: :func:`rewrite_report`, the report written
  again from a saved state (`torchrl-aops report`);
- `_inputs.py`: the inputs checked and read once, before any state is written
  (:func:`~torchrl_aops.workflow.run.steps.load_candidates`, the env probe, the
  policies' check, the logger's arguments);
- `_restore.py` and `_replay.py`: the run's selector built from its state (the last
  snapshot, then the log beyond it).

Nothing is imported here: `suggest` and `status` rebuild a selector through
`_restore.py` without importing the steps' torchrl.
"""
