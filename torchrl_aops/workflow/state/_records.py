"""What the state's rows hold: an observed return, and the OPE keys of a candidate record."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class Observation:
    """One observed episodic return.

    Attributes:
        id: unique observation id (a uuid4 hex unless given).
        candidate: id of the candidate that ran the episode.
        index: index of that candidate in the store.
        value: the return fed to the selector (discounted episodic return).
        seed: episode seed, or `None` if unknown.
        timestamp: ISO 8601 UTC time the observation was recorded.
        info: extra JSON-compatible details (undiscounted return, length, ...).
    """

    id: str
    candidate: str
    index: int
    value: float
    seed: int | None
    timestamp: str
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record."""
        return asdict(self)


# The OPE sources a candidate record may hold, in the selector's order: the source's name (as
# `--ope` spells it), its value and stderr keys, and the diagnostics the report shows, recorded
# as `<name>_<diagnostic>` (`fqe_td_error`, ...; the values caches in `_cache.py` keep them).
OPE_SOURCES = (
    ("fqe", "ope", "ope_stderr", ("td_error", "diverged", "stopped_early", "steps")),
    ("model", "ope_model", "ope_model_stderr", ("disagreement", "diverged")),
)
# (value key, stderr key) of each source.
OPE_RECORD_KEYS = tuple((v, e) for _, v, e, _ in OPE_SOURCES)


def ope_sources(records) -> list[tuple[str, str]]:
    """The OPE sources that the candidate records hold (any candidate with a value)."""
    return [(v, e) for v, e in OPE_RECORD_KEYS if any(r.get(v) is not None for r in records)]
