"""`python -m torchrl_aops.workflow.cli`: the console script `torchrl-aops`."""

from .app import main

if __name__ == "__main__":  # pragma: no cover
    main()
