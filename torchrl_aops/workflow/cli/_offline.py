"""`fqe` and `fingerprint`: the offline steps of a run on their own, through its caches."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from ._errors import _LIBRARY_ERRORS, _fail
from ._options import (
    CheckpointDir,
    Dataset,
    DatasetDownload,
    DatasetOptions,
    FollowSymlinks,
    FqeOption,
    Gamma,
    McapSpecFile,
    NumStates,
    Out,
    PolicyFactory,
    Seed,
    Strict,
    TrustPickles,
)
from ._parse import _dataset, _fqe_options
from .app import app


def _policies(
    checkpoint_dir: Path, policy_factory: str, trust_pickles: bool, follow_symlinks: bool
):
    from ..run.front import load_candidates

    cands, skipped = load_candidates(
        checkpoint_dir,
        policy_factory,
        trust_pickles=trust_pickles,
        follow_symlinks=follow_symlinks,
    )
    for line in skipped:
        typer.echo(f"skipped: {line}", err=True)
    ids = [c.id for c in cands.present]
    return ids, [cands.load(c) for c in ids]


@app.command()
def fqe(
    checkpoint_dir: Path = CheckpointDir,
    policy_factory: str = PolicyFactory,
    dataset: str = Dataset,
    out: Path = Out,
    gamma: float = Gamma,
    dataset_option: list[str] | None = DatasetOptions,
    dataset_download: bool = DatasetDownload,
    mcap_spec: Path | None = McapSpecFile,
    strict: bool = Strict,
    seed: int = Seed,
    fqe_option: list[str] | None = FqeOption,
    trust_pickles: bool = TrustPickles,
    follow_symlinks: bool = FollowSymlinks,
) -> None:
    """Estimate every checkpoint's value offline with FQE (cached in OUT/fqe.json).

    Prints one line per checkpoint: its id, value and standard error.
    """
    fqe_kwargs = _fqe_options(fqe_option, gamma, seed)
    try:
        ids, policies = _policies(checkpoint_dir, policy_factory, trust_pickles, follow_symlinks)
        from .._cache import compute_fqe

        found = compute_fqe(
            ids,
            policies,
            _dataset(dataset, mcap_spec, strict, dataset_option, dataset_download),
            out,
            gamma=gamma,
            seed=seed,
            fqe_kwargs=fqe_kwargs,
            progress=sys.stderr.isatty(),
            trust_pickles=trust_pickles,
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    assert found is not None  # `None` is only for `cached_only`
    values, errs, _ = found
    for cid, v, e in zip(ids, values.tolist(), errs.tolist(), strict=True):
        typer.echo(f"{cid}\t{v:.6g}\t{e:.3g}")


@app.command()
def fingerprint(
    checkpoint_dir: Path = CheckpointDir,
    policy_factory: str = PolicyFactory,
    dataset: str = Dataset,
    out: Path = Out,
    dataset_option: list[str] | None = DatasetOptions,
    dataset_download: bool = DatasetDownload,
    mcap_spec: Path | None = McapSpecFile,
    strict: bool = Strict,
    num_states: int = NumStates,
    seed: int = Seed,
    trust_pickles: bool = TrustPickles,
    follow_symlinks: bool = FollowSymlinks,
) -> None:
    """Fingerprint every checkpoint's actions on offline states (cached in OUT/fingerprints.pt).

    Writes the `(K, K)` distance matrix to OUT/distances.json and prints its size.
    """
    try:
        ids, policies = _policies(checkpoint_dir, policy_factory, trust_pickles, follow_symlinks)
        from .._cache import compute_fingerprints

        d = compute_fingerprints(
            ids,
            policies,
            _dataset(dataset, mcap_spec, strict, dataset_option, dataset_download),
            out,
            num_states=num_states,
            seed=seed,
            trust_pickles=trust_pickles,
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    path = Path(out) / "distances.json"
    path.write_text(json.dumps({"ids": ids, "distances": d.tolist()}, indent=1) + "\n")
    typer.echo(f"{len(ids)} candidates; distances written to {path}")
