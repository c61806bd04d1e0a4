"""A run's state on disk: what survives a kill, and nothing that interprets it.

- :mod:`~torchrl_aops.workflow.state.store`: :class:`SelectionStore`, the SQLite log of
  a run (candidates, settings, slots, returns, retractions, the trace), its lock, the
  distances file and the migration of a 0.1 `state.json`;
- `_snapshot.py`: the selector snapshot file (`selector.pt`) and the log position it
  reflects.

The state stores: it returns what was observed and never builds or drives a selector
(`tests/test_architecture.py` keeps it from importing one). The selector is rebuilt from
it by `workflow/run/_restore.py`, through :meth:`torchrl_aops.workflow.rundir.RunDir.selector`.
Nothing is imported here, so that `torchrl_aops.workflow.state.store` loads without torch.
"""
