"""`ActivePolicySelector`: which policy to roll out next, and which one to deploy."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Literal, overload

import numpy as np
import torch

from . import acquisition as acq
from .distances import action_distances, as_distance_matrix
from .models.gp import DEFAULT_VARIANCE_BANDWIDTH, GPPriors, NoiseModel, PolicyGP
from .models.independent import IndependentModel
from .models.kernels import KernelName
from .models.trust import TRUST_NAMES, OPETrust, TrustName, TrustPriors
from .observations import PolicyObservations
from .posterior import PolicyPosterior

__all__ = ["ActivePolicySelector"]

ModelName = Literal["gp", "independent"]
_STATE_VERSION = 1


def _vector(x, name: str, length: int | None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().to("cpu", torch.float64)
    else:
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as err:
            raise TypeError(
                f"Expected `{name}` to be a tensor or array of numbers, got {type(x).__name__}."
            ) from err
    return t


def _ope_matrix(ope, k: int, name: str) -> torch.Tensor:
    t = _vector(ope, name, k)
    if t.ndim == 1:
        t = t.unsqueeze(0)
    if t.ndim != 2 or t.shape[1] != k:
        raise ValueError(
            f"Expected `{name}` of shape ({k},) or (M, {k}) for {k} policies, got shape "
            f"{tuple(t.shape)}."
        )
    if bool(torch.isinf(t).any()):
        raise ValueError(f"Expected `{name}` to be finite (nan marks a missing estimate), got inf.")
    return t.clone()


class ActivePolicySelector:
    """Active offline policy selection over K candidate policies (A-OPS).

    A model (a GP over policies whose kernel is a function of policy
    distances, or independent arms) turns the OPE estimates and the returns
    observed so far into a posterior over the policies' values; an acquisition
    function (UCB by default) turns it into the next policy to roll out, and the
    recommendation is the arg-max of the posterior mean.

    Args:
        distances: `(K, K)` policy distances (tensor or array), e.g. from
            :func:`torchrl_aops.action_distances` of action fingerprints.
        ope: `(K,)` OPE estimates, `(M, K)` from M OPE sources (nan: missing),
            or None.
        ope_stderr: known standard errors of `ope`, same shape (e.g. FQE's
            bootstrap errors), or None.
        names: optional K distinct policy names, accepted wherever an index is.
        model: `"gp"` (A-OPS) or `"independent"` (the paper's `Ind`).
        acquisition: `"ucb"`, `"uniform"`, `"ei"`, `"thompson"` or
            `"epsilon_greedy"`.
        seed: seed of the selector's random choices.
        kernel: GP kernel of the distances: `"matern12+52"` (default,
            `0.2 * Matérn 1/2 + 0.8 * Matérn 5/2`), `"matern12"` (the paper),
            `"matern32"`, `"matern52"`, `"rbf"`.
        noise: `"pooled"` (default: each policy's return variance is the
            scatter of its own and similar policies' returns, pooled with
            weights `exp(-d / (variance_bandwidth * mean distance))`, zero
            beyond 6 such bandwidths, and widened to the Student-t variance
            of an estimate with that few degrees of freedom; the shared,
            fitted variance until there is nearby scatter),
            `"homoscedastic"` (one return variance, the paper) or
            `"heteroscedastic"` (per-policy return variances shrunk to a
            shared one by empirical Bayes).
        variance_bandwidth: pooling distance of `noise="pooled"`, as a
            fraction of the mean policy distance.
        tie_noise: one noise variance for OPE and returns (the released code).
        sqrt_beta: UCB exploration weight (5 in the paper).
        epsilon: exploration rate of `"epsilon_greedy"`.
        initial_random: without OPE, the first suggestions that are uniform.
        refit_max_iter: L-BFGS iterations of the warm-started MAP refit after
            each observation (the first fit runs to convergence).
        refit_every: refit the hyper-parameters every this many observations
            (the posterior itself is always updated). None: every observation
            up to 100 policies, every `K // 100` beyond, which keeps a step at
            K=1000 near 100 ms.
        prior_mean: `"pessimistic"` (GP prior mean at the lowest observed
            value; default) or `"constant"` (fitted, the paper).
        priors: GP hyper-parameter priors, see :class:`torchrl_aops.selection.models.gp.GPPriors`.
        independent_prior: `(alpha, beta)` of the independent model's noise prior.
        ope_trust: how each policy's OPE noise may differ (GP only; see
            :mod:`torchrl_aops.selection.models.trust`): `"shared"` (default:
            one noise per OPE source, the paper), `"support"` (the noise grows
            with `ope_support`, the growth fitted), `"outlier"` (a
            heavy-tailed, per-policy multiplier) or `"support+outlier"`.
        ope_support: `(K,)` non-negative distance of each policy from the
            offline data's support, e.g.
            :func:`torchrl_aops.offline.support.support_distances`; needed by
            the `"support"` kinds of `ope_trust`.
        trust_priors: priors of the trust parameters, see
            :class:`~torchrl_aops.selection.models.trust.TrustPriors`.

    Examples:
        >>> import torch
        >>> d = torch.tensor([[0.0, 0.2, 1.0], [0.2, 0.0, 1.0], [1.0, 1.0, 0.0]])
        >>> sel = ActivePolicySelector(d, ope=[10.0, 12.0, 5.0], seed=0)
        >>> k = sel.suggest()
        >>> sel.observe(k, 11.0)
        >>> sel.recommend() in (0, 1, 2)
        True
        >>> mean, std = sel.posterior()
        >>> mean.shape, std.shape
        (torch.Size([3]), torch.Size([3]))
    """

    def __init__(
        self,
        distances,
        ope=None,
        *,
        ope_stderr=None,
        names: Sequence[str] | None = None,
        model: ModelName = "gp",
        acquisition: acq.AcquisitionName = "ucb",
        seed: int = 0,
        kernel: KernelName = "matern12+52",
        noise: NoiseModel = "pooled",
        variance_bandwidth: float = DEFAULT_VARIANCE_BANDWIDTH,
        tie_noise: bool = False,
        sqrt_beta: float = 5.0,
        epsilon: float = 0.1,
        initial_random: int = 5,
        refit_max_iter: int = 10,
        refit_every: int | None = None,
        priors: GPPriors | None = None,
        prior_mean: Literal["pessimistic", "constant"] = "pessimistic",
        independent_prior: tuple[float, float] = (1.0, 1000.0),
        ope_trust: TrustName = "shared",
        ope_support=None,
        trust_priors: TrustPriors | None = None,
    ):
        d = as_distance_matrix(distances)
        k = d.shape[0]
        if ope_trust not in TRUST_NAMES:
            raise ValueError(f"Expected `ope_trust` in {TRUST_NAMES}, got {ope_trust!r}.")
        support_t = None
        if ope_support is not None:
            support_t = _vector(ope_support, "ope_support", k).flatten()
            if support_t.numel() != k:
                raise ValueError(
                    f"Expected `ope_support` of shape ({k},) for {k} policies, got shape "
                    f"{tuple(support_t.shape)}."
                )
            if not bool(torch.isfinite(support_t).all()) or bool((support_t < 0).any()):
                raise ValueError(
                    f"Expected `ope_support` to be finite and >= 0, got {support_t.tolist()}."
                )
        if "support" in ope_trust and support_t is None:
            raise ValueError(
                f"Expected `ope_support` (one distance from the data per policy) with "
                f"ope_trust={ope_trust!r}, got None."
            )
        if ope_trust != "shared" and ope is None:
            raise ValueError(
                f"Expected `ope` with ope_trust={ope_trust!r} (it scales the OPE noise), got None."
            )
        if model not in ("gp", "independent"):
            raise ValueError(f"Expected `model` in ('gp', 'independent'), got {model!r}.")
        if acquisition not in ("ucb", "uniform", "ei", "thompson", "epsilon_greedy"):
            raise ValueError(
                "Expected `acquisition` in ('ucb', 'uniform', 'ei', 'thompson', 'epsilon_greedy'), "
                f"got {acquisition!r}."
            )
        if not isinstance(seed, numbers.Integral):
            raise TypeError(f"Expected `seed` to be an int, got {type(seed).__name__}.")
        if not (isinstance(sqrt_beta, numbers.Real) and sqrt_beta >= 0):
            raise ValueError(f"Expected `sqrt_beta` >= 0, got {sqrt_beta!r}.")
        if isinstance(variance_bandwidth, bool) or not (
            isinstance(variance_bandwidth, numbers.Real) and variance_bandwidth > 0
        ):
            raise ValueError(
                f"Expected a positive `variance_bandwidth`, got {variance_bandwidth!r}."
            )
        if not (isinstance(epsilon, numbers.Real) and 0 <= epsilon <= 1):
            raise ValueError(f"Expected `epsilon` in [0, 1], got {epsilon!r}.")
        ope_t = None if ope is None else _ope_matrix(ope, k, "ope")
        stderr_t = None
        if ope_stderr is not None:
            if ope_t is None:
                raise ValueError("Got `ope_stderr` without `ope`; pass the OPE estimates too.")
            stderr_t = _ope_matrix(ope_stderr, k, "ope_stderr")
            if stderr_t.shape != ope_t.shape:
                raise ValueError(
                    f"Expected `ope_stderr` with the shape of `ope` {tuple(ope_t.shape)}, "
                    f"got {tuple(stderr_t.shape)}."
                )
            if bool((stderr_t < 0).any()):
                raise ValueError("Expected `ope_stderr` >= 0, got negative entries.")
        self._names = self._check_names(names, k)
        self.config = {
            "model": model,
            "acquisition": acquisition,
            "seed": int(seed),
            "kernel": kernel,
            "noise": noise,
            "variance_bandwidth": float(variance_bandwidth),
            "tie_noise": bool(tie_noise),
            "sqrt_beta": float(sqrt_beta),
            "epsilon": float(epsilon),
            "initial_random": int(initial_random),
            "refit_max_iter": int(refit_max_iter),
            "refit_every": None if refit_every is None else int(refit_every),
            "prior_mean": prior_mean,
            "independent_prior": tuple(float(v) for v in independent_prior),
            "ope_trust": ope_trust,
        }
        self._priors = priors
        self._trust_priors = trust_priors
        self._support = support_t
        self._distances = d
        self._obs = PolicyObservations.empty(k, ope=ope_t, ope_stderr=stderr_t)
        self._history: list[tuple[int, float]] = []
        self._generator = torch.Generator().manual_seed(int(seed))
        self._model = self._make_model()
        self._fitted = False  # has the model ever been fitted
        self._dirty = True  # observations changed since the last fit
        self._posterior: PolicyPosterior | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_fingerprints(cls, actions, ope=None, *, metric="auto", scale=None, **kwargs):
        """Build a selector from `(K, S, *action_shape)` actions of K policies on S shared states.

        The distance is the mean Euclidean distance between actions (Hamming
        for integer actions), see :func:`torchrl_aops.action_distances`.
        """
        return cls(action_distances(actions, metric=metric, scale=scale), ope, **kwargs)

    def _make_model(self):
        c = self.config
        if c["model"] == "independent":
            a, b = c["independent_prior"]
            return IndependentModel(alpha=a, beta=b)
        return PolicyGP(
            self._distances,
            kernel=c["kernel"],
            num_ope_sources=self._obs.num_sources,
            noise=c["noise"],
            variance_bandwidth=c.get("variance_bandwidth", DEFAULT_VARIANCE_BANDWIDTH),
            tie_noise=c["tie_noise"],
            priors=self._priors,
            mean=c["prior_mean"],
            trust=self._make_trust(),
        )

    def _make_trust(self) -> OPETrust | None:
        kind = self.config.get("ope_trust", "shared")
        if kind == "shared":
            return None
        return OPETrust(kind, support=self._support, priors=self._trust_priors)

    @staticmethod
    def _check_names(names, k: int) -> list[str]:
        if names is None:
            return [str(i) for i in range(k)]
        names = list(names)
        if len(names) != k:
            raise ValueError(f"Expected {k} `names`, one per policy, got {len(names)}.")
        if not all(isinstance(n, str) for n in names):
            raise TypeError("Expected `names` to be strings.")
        if len(set(names)) != k:
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"Expected distinct `names`, got duplicates {dup}.")
        return names

    # ------------------------------------------------------------------ properties
    @property
    def num_policies(self) -> int:
        return self._distances.shape[0]

    @property
    def names(self) -> list[str]:
        return list(self._names)

    @property
    def distances(self) -> torch.Tensor:
        return self._distances.clone()

    @property
    def counts(self) -> torch.Tensor:
        """`(K,)` number of returns observed per policy."""
        return self._obs.count.to(torch.long)

    @property
    def history(self) -> list[tuple[int, float]]:
        """Every observation `(policy index, return)` in order."""
        return list(self._history)

    @property
    def model(self):
        return self._model

    @property
    def observations(self) -> PolicyObservations:
        return self._obs.clone()

    def index(self, policy: int | str) -> int:
        """The index of a policy given by index or name."""
        if isinstance(policy, str):
            try:
                return self._names.index(policy)
            except ValueError:
                raise ValueError(
                    f"Unknown policy name {policy!r}; known names: {self._names[:10]}..."
                ) from None
        if isinstance(policy, (bool, np.bool_)) or not isinstance(
            policy, (numbers.Integral, torch.Tensor)
        ):
            raise TypeError(
                f"Expected `policy` to be an int index or a name, got {type(policy).__name__}."
            )
        if isinstance(policy, torch.Tensor):
            if policy.numel() != 1 or policy.is_floating_point():
                raise TypeError(
                    f"Expected `policy` to be an integer scalar, got tensor {policy!r}."
                )
            policy = int(policy)
        policy = int(policy)
        if not 0 <= policy < self.num_policies:
            raise ValueError(f"Expected `policy` in [0, {self.num_policies}), got {policy}.")
        return policy

    # ------------------------------------------------------------------ core loop
    def observe(self, policy: int | str, value: float) -> None:
        """Record one episodic (discounted) return of `policy`.

        Raises:
            ValueError: unknown policy, or a nan/infinite return (nothing is recorded).
            TypeError: a non-numeric return.
        """
        k = self.index(policy)
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                raise ValueError(
                    f"Expected one return for `value`, got a tensor of shape {tuple(value.shape)}."
                )
            value = value.item()
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise TypeError(f"Expected `value` to be a real number, got {type(value).__name__}.")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(
                f"Expected `value` to be finite, got {value} for policy {k}; "
                "drop the episode or fix the environment's reward."
            )
        self._obs.add_return(k, value)
        self._history.append((k, value))
        self._dirty = True
        self._posterior = None

    def observe_many(self, policies: Sequence[int | str], values: Sequence[float]) -> None:
        """Record several returns; all are validated before any is recorded."""
        policies, values = list(policies), list(values)
        if len(policies) != len(values):
            raise ValueError(
                f"Expected as many `values` as `policies`, got {len(values)} and {len(policies)}."
            )
        for p, v in zip(policies, values, strict=True):
            self.index(p)  # validates without recording
            if not (isinstance(v, numbers.Real) and math.isfinite(float(v))):
                raise ValueError(
                    f"Expected finite returns in `values`, got {v!r} for policy {p!r}."
                )
        for p, v in zip(policies, values, strict=True):
            self.observe(p, v)

    def _refit(self) -> None:
        if not self._dirty:
            return
        if isinstance(self._model, PolicyGP):
            every = self.config.get("refit_every") or max(1, self.num_policies // 100)
            if not self._fitted:
                _, scale = self._obs.location_scale()
                self._model.reset_hyperparameters(scale)
                self._model.fit(self._obs, max_iter=200)
            elif len(self._history) <= 10 or len(self._history) % every == 0:
                self._model.fit(self._obs, max_iter=self.config["refit_max_iter"])
        self._fitted = True
        self._dirty = False
        self._posterior = None

    def fit(self) -> None:
        """Refit the model to everything observed (done lazily by the other calls)."""
        self._refit()

    def _current_posterior(self) -> PolicyPosterior:
        self._refit()
        if self._posterior is None:
            self._posterior = self._model.posterior(self._obs)
        return self._posterior

    def posterior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and standard deviation of each policy's value, `(K,)` each."""
        post = self._current_posterior()
        return post.mean.clone(), post.std.clone()

    def joint_posterior(self) -> PolicyPosterior:
        """The joint posterior (mean and `(K, K)` covariance)."""
        return self._current_posterior()

    def recommend(self) -> int:
        """The policy to deploy: the arg-max of the posterior mean."""
        return int(self._current_posterior().mean.argmax())

    def recommend_name(self) -> str:
        return self._names[self.recommend()]

    def _scores(self, post: PolicyPosterior) -> torch.Tensor:
        c = self.config
        a = c["acquisition"]
        if a == "ucb":
            return acq.upper_confidence_bound(post, c["sqrt_beta"])
        if a == "ei":
            return acq.expected_improvement(post)
        if a == "thompson":
            return acq.thompson(post, self._generator)
        if a == "epsilon_greedy":
            return acq.epsilon_greedy(post, c["epsilon"], self._generator)
        return acq.uniform(post, self._generator)

    def _random_phase(self, num_pending: int) -> bool:
        return (
            self._obs.num_sources == 0
            and len(self._history) + num_pending < self.config["initial_random"]
        )

    @overload
    def suggest(self, n: None = None, *, pending: Sequence[int | str] = ()) -> int: ...

    @overload
    def suggest(self, n: int, *, pending: Sequence[int | str] = ()) -> list[int]: ...

    def suggest(
        self, n: int | None = None, *, pending: Sequence[int | str] = ()
    ) -> int | list[int]:
        """The next policy to roll out, or a batch of `n` for parallel rollouts.

        Without OPE the first `initial_random` suggestions are uniform (the
        paper's recipe). A batch conditions on the pending suggestions as if
        their posterior mean had been observed ("kriging believer"), so it
        spreads over policies the way sequential suggestions would, instead of
        repeating the arg-max; Thompson sampling draws one joint sample per
        suggestion.

        Args:
            n: batch size; None returns a single int.
            pending: policies (indices or names) whose rollouts are running and
                not yet observed, e.g. on other workers. The suggestion
                conditions on them the same way, so a worker that frees up
                early can be refilled without waiting for the others.

        Examples:
            >>> sel = ActivePolicySelector([[0.0, 1.0], [1.0, 0.0]], ope=[1.0, 2.0], seed=0)
            >>> first = sel.suggest()
            >>> isinstance(sel.suggest(pending=[first]), int)
            True
        """
        if isinstance(pending, (str, numbers.Integral, torch.Tensor)):
            raise TypeError(
                f"Expected `pending` to be a sequence of policies, got {type(pending).__name__}."
            )
        running = []
        for p in pending:
            try:
                running.append(self.index(p))
            except (TypeError, ValueError) as err:
                raise type(err)(f"Bad entry {p!r} in `pending`: {err}") from None
        if n is None:
            return self._suggest_batch(1, running)[0]
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise ValueError(f"Expected `n` to be a positive int, got {n!r}.")
        return self._suggest_batch(int(n), running)

    def _suggest_batch(self, n: int, pending: Sequence[int] = ()) -> list[int]:
        post = self._current_posterior()
        believe = self.config["acquisition"] not in ("uniform", "thompson")
        fantasy = None

        def believed(post, ks):
            # Condition on `ks` as if their posterior means had been observed.
            nonlocal fantasy
            if not (believe and ks):
                return post
            fantasy = self._obs.clone() if fantasy is None else fantasy
            for k in ks:
                fantasy.add_return(k, float(post.mean[k]))
            return self._model.posterior(fantasy)

        post = believed(post, list(pending))
        out: list[int] = []
        for i in range(n):
            if self._random_phase(len(pending) + i):
                out.append(int(torch.randint(self.num_policies, (1,), generator=self._generator)))
                continue
            k = acq.select(self._scores(post), self._generator)
            out.append(k)
            if i + 1 < n:
                post = believed(post, [k])
        return out

    # ------------------------------------------------------------------ beyond the paper
    def _sample_generator(self) -> torch.Generator:
        # Independent of the suggestion stream, so asking never changes what comes next.
        return torch.Generator().manual_seed(self.config["seed"] * 1_000_003 + len(self._history))

    def probability_best(self, num_samples: int = 4096) -> torch.Tensor:
        """`(K,)` posterior probability that each policy is the best, from joint samples."""
        return self._current_posterior().probability_best(num_samples, self._sample_generator())

    def expected_regret(self, num_samples: int = 4096) -> float:
        """Posterior expected simple regret of the current recommendation.

        A caller can stop rolling out once this falls below what a wrong
        choice would cost.
        """
        return self._current_posterior().expected_regret(
            self.recommend(), num_samples, self._sample_generator()
        )

    # ------------------------------------------------------------------ growing the set
    def add_policy(
        self,
        distances,
        ope=None,
        *,
        ope_stderr=None,
        name: str | None = None,
        support: float | None = None,
    ) -> int:
        """Add a candidate (e.g. a new checkpoint during training); returns its index.

        Args:
            distances: `(K,)` distances of the new policy to the existing ones
                (or `(K + 1,)` ending with its zero self-distance).
            ope: its OPE estimate, `(M,)` for M sources, or None (missing).
            ope_stderr: its known OPE standard error(s), if the selector has them.
            name: its name (default: its index).
            support: its distance from the data's support, if the selector
                has `ope_support` (needed with a `"support"` `ope_trust`).
        """
        k = self.num_policies
        row = _vector(distances, "distances", k).flatten()
        if row.numel() == k + 1:
            if abs(float(row[-1])) > 1e-8:
                raise ValueError(
                    "Expected the last entry of `distances` (self-distance) to be 0, got "
                    f"{float(row[-1])}."
                )
            row = row[:k]
        if row.numel() != k:
            raise ValueError(f"Expected `distances` of length {k} (or {k + 1}), got {row.numel()}.")
        if not bool(torch.isfinite(row).all()) or bool((row < 0).any()):
            raise ValueError("Expected `distances` to be finite and non-negative.")
        m = self._obs.num_sources
        if ope is None:
            col = torch.full((m,), float("nan"), dtype=torch.float64)
        else:
            if m == 0:
                raise ValueError(
                    "This selector was built without OPE; pass `ope=None` for new policies."
                )
            col = _vector(ope, "ope", m).flatten()
            if col.numel() != m or bool(torch.isinf(col).any()):
                raise ValueError(f"Expected `ope` with {m} finite value(s), got {col.tolist()}.")
        err_col = None
        if ope_stderr is not None:
            if self._obs.ope_stderr is None:
                raise ValueError("This selector has no `ope_stderr`; pass `ope_stderr=None`.")
            err_col = _vector(ope_stderr, "ope_stderr", m).flatten()
            if err_col.numel() != m or bool((err_col < 0).any()):
                raise ValueError(
                    f"Expected `ope_stderr` with {m} value(s) >= 0, got {err_col.tolist()}."
                )
        if support is not None and self._support is None:
            raise ValueError("This selector has no `ope_support`; pass `support=None`.")
        if self._support is not None:
            if support is None or not math.isfinite(float(support)) or float(support) < 0:
                raise ValueError(
                    "Expected `support` (a finite distance >= 0) for the new policy of a selector "
                    f"with `ope_support`, got {support!r}."
                )
        name = str(k) if name is None else name
        if not isinstance(name, str):
            raise TypeError(f"Expected `name` to be a string, got {type(name).__name__}.")
        if name in self._names:
            raise ValueError(f"Expected a new policy name, got {name!r} which is already used.")
        d = torch.zeros(k + 1, k + 1, dtype=torch.float64)
        d[:k, :k] = self._distances
        d[k, :k] = row
        d[:k, k] = row
        self._distances = as_distance_matrix(d)
        self._obs.extend(col, err_col)
        self._names.append(name)
        if self._support is not None:
            extra = torch.tensor([float(support)], dtype=torch.float64)
            self._support = torch.cat([self._support, extra])
        if isinstance(self._model, PolicyGP):
            if self._model.trust is not None and self._model.trust.use_support:
                self._model.trust.set_support(self._support)
            self._model.set_distances(self._distances)
        self._dirty = True
        self._posterior = None
        return k

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Everything needed to resume exactly: config, data, hyper-parameters, RNG."""
        model_state = None
        if isinstance(self._model, PolicyGP):
            model_state = {n: t.detach().clone() for n, t in self._model.state_dict().items()}
        return {
            "version": _STATE_VERSION,
            "config": dict(self.config),
            "priors": self._priors,
            "trust_priors": self._trust_priors,
            "support": None if self._support is None else self._support.clone(),
            "distances": self._distances.clone(),
            "names": list(self._names),
            "ope": self._obs.ope.clone(),
            "ope_stderr": None if self._obs.ope_stderr is None else self._obs.ope_stderr.clone(),
            "history": list(self._history),
            "model": model_state,
            "fitted": self._fitted,
            "dirty": self._dirty,
            "rng": self._generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict`; later suggestions are identical to the saved run's."""
        if not isinstance(state, dict) or state.get("version") != _STATE_VERSION:
            raise ValueError(
                f"Expected a selector state_dict of version {_STATE_VERSION}, "
                f"got {state.get('version') if isinstance(state, dict) else type(state).__name__}."
            )
        self.config = dict(state["config"])
        self.config["independent_prior"] = tuple(self.config["independent_prior"])
        self._priors = state["priors"]
        self._trust_priors = state.get("trust_priors")
        support = state.get("support")
        self._support = None if support is None else support.clone()
        self._distances = as_distance_matrix(state["distances"])
        self._names = list(state["names"])
        stderr = state["ope_stderr"]
        self._obs = PolicyObservations.empty(
            self._distances.shape[0],
            ope=state["ope"].clone(),
            ope_stderr=None if stderr is None else stderr.clone(),
        )
        self._history = []
        for k, v in state["history"]:
            self._obs.add_return(int(k), float(v))
            self._history.append((int(k), float(v)))
        self._model = self._make_model()
        if state["model"] is not None:
            self._model.load_state_dict(state["model"])
        self._fitted = bool(state["fitted"])
        self._dirty = bool(state["dirty"])
        self._generator = torch.Generator()
        self._generator.set_state(state["rng"])
        self._posterior = None

    def summary(self) -> list[dict]:
        """One row per policy: name, OPE, returns observed, posterior mean/std, P(best)."""
        mean, std = self.posterior()
        pb = self.probability_best()
        rows = []
        for k in range(self.num_policies):
            ope = self._obs.ope[:, k]
            rows.append(
                {
                    "index": k,
                    "name": self._names[k],
                    "ope": [None if math.isnan(v) else v for v in ope.tolist()],
                    "num_returns": int(self._obs.count[k]),
                    "mean_return": float(self._obs.mean[k]) if self._obs.count[k] > 0 else None,
                    "posterior_mean": float(mean[k]),
                    "posterior_std": float(std[k]),
                    "probability_best": float(pb[k]),
                }
            )
        return rows
