"""A run's one-line messages to the user, on stderr (stdout is for the result)."""

from __future__ import annotations

import sys


def say(message: str) -> None:
    """Print `torchrl-aops: message` on stderr, at once."""
    print(f"torchrl-aops: {message}", file=sys.stderr, flush=True)
