"""What the state's rows hold: an observed return, and the OPE keys of a candidate record."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from ..ope_sources import ope_record_keys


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


# (value key, stderr key) of each OPE source a candidate record may hold, in the selector's
# order (`workflow/ope_sources.py` declares the sources).
OPE_RECORD_KEYS = ope_record_keys()


def ope_sources(records) -> list[tuple[str, str]]:
    """The OPE sources that the candidate records hold (any candidate with a value)."""
    keys = ope_record_keys()  # the registry's now (a source registered after this import too)
    return [(v, e) for v, e in keys if any(r.get(v) is not None for r in records)]
