"""The MAP fit of :class:`~torchrl_aops.selection.models.gp.PolicyGP`'s hyper-parameters.

The observations in standardised units (the objective's data), the hyper-parameters
as the flat vector of :mod:`~torchrl_aops.selection.models._gp_objective` and back,
the L-BFGS-B search over them, and the empirical-Bayes fit of how much the return
noise differs between policies. A part of the model, not a model.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import torch
from scipy.optimize import minimize

from ..observations import PolicyObservations
from ._gp_objective import (
    DistanceCovariance,
    KernelCovariance,
    ObjectiveData,
    evaluate,
    unpack,
)
from ._gp_parameters import GPParameters
from ._gp_priors import inverse_gamma_parameters
from .noise import fit_variance_prior, pooled_variances, pooling_weights


class GPFit(GPParameters):
    """The fitting methods of :class:`~torchrl_aops.selection.models.gp.PolicyGP`.

    A part of the model, not a model.
    """

    def _pooled(self, obs: PolicyObservations, scale: float) -> np.ndarray:
        """Pooled return variances in standardised units (nan: the shared sigma_r^2)."""
        if self._pool_weights is None:
            bandwidth = self.variance_bandwidth * self._mean_distance
            self._pool_weights = pooling_weights(self.distances.numpy(), bandwidth)
        count = obs.count.numpy()
        # Only policies with returns use theirs (the others' returns weigh nothing).
        return pooled_variances(
            self._pool_weights, count, (obs.m2 / scale**2).numpy(), rows=np.flatnonzero(count > 0)
        )

    def fit_noise(self, obs: PolicyObservations) -> None:
        """Empirical-Bayes fit of how much return noise differs between policies."""
        if self.noise != "heteroscedastic" or not bool((obs.count > 1).any()):
            return
        _, scale = self.units(obs)
        mode, spread = self.priors.variance_alpha
        vp = fit_variance_prior(
            obs.count,
            obs.m2 / scale**2,
            float(self.return_noise.detach()),
            alpha_mode=mode,
            alpha_spread=spread,
            init=float(self.variance_alpha),
        )
        self.variance_alpha.fill_(vp.alpha)

    def log_posterior(self, obs: PolicyObservations) -> float:
        """Unnormalised log posterior of the current hyper-parameters (the MAP objective).

        The log density of every observation (OPE values and returns) plus the
        hyper-parameters' log priors, in standardised units.
        """
        data = self._objective_data(obs)
        theta, fixed = self._theta(data)
        return -float(evaluate(theta, data, fixed, want_grad=False)[0])

    def _covariance_term(self, idx: np.ndarray | None = None):
        if self.is_custom_kernel:
            return KernelCovariance(self.kernel, self.num_policies, indices=idx)
        p = self.priors
        kern = self.distance_kernel
        lprior = kern.lengthscale_prior
        d = kern.distances.numpy()
        return DistanceCovariance(
            d if idx is None else d[np.ix_(idx, idx)],
            kern.components,
            p_out=(p.outputscale[1], p.outputscale[0] * (p.outputscale[1] + 1.0)),
            p_len=(float(lprior.concentration), float(lprior.rate)),
        )

    def fit_subset(self, obs: PolicyObservations) -> np.ndarray | None:
        """The policies whose observations the MAP fit reads (None: all; see `fit_policies`).

        Every policy with returns, and a fixed random `fit_policies` of the
        others (the same ones at every refit, so warm starts stay warm).
        """
        k = self.num_policies
        if self.fit_policies is None or k <= self.fit_policies or self.trust is not None:
            return None
        if self._subset_order is None:
            self._subset_order = np.random.default_rng(0).permutation(k)
        fill = self._subset_order[: self.fit_policies]
        return np.union1d(fill, np.flatnonzero(obs.count.numpy() > 0))

    def _objective_data(
        self, obs: PolicyObservations, idx: np.ndarray | None = None
    ) -> ObjectiveData:
        """The observations in standardised units; `idx`: of these policies only."""
        centre, scale = self.units(obs)
        ope = ((obs.ope - centre) / scale).numpy()
        mask = (~np.isnan(ope)).astype(np.float64)
        known = np.zeros_like(ope)
        if obs.ope_stderr is not None:
            known = np.nan_to_num((obs.ope_stderr.numpy() / scale) ** 2)
        p = self.priors
        m = obs.num_sources
        fit_ope = m > 0 and not self.tie_noise and (obs.ope_stderr is None or self.learn_ope_noise)
        fit_ret = self.tie_noise and m > 0 or obs.num_returns > 0
        pooled = self._pooled(obs, scale) if self.noise == "pooled" else None
        count, rbar = obs.count.numpy(), ((obs.mean - centre) / scale).numpy()
        m2 = (obs.m2 / scale**2).numpy()
        ope = np.nan_to_num(ope)
        if idx is not None:
            ope, mask, known = ope[:, idx], mask[:, idx], known[:, idx]
            count, rbar, m2 = count[idx], rbar[idx], m2[idx]
            pooled = None if pooled is None else pooled[idx]
        return ObjectiveData(
            covariance=self._covariance_term(idx),
            ope=ope,
            mask=mask,
            known_var=known,
            count=count,
            rbar=rbar,
            m2=m2,
            hetero_alpha=float(self.variance_alpha) if self.noise == "heteroscedastic" else None,
            tie=self.tie_noise,
            learn_ope=self.learn_ope_noise or obs.ope_stderr is None,
            fit_ope=fit_ope,
            fit_ret=fit_ret,
            p_bias=(p.bias[1], p.bias[0] * (p.bias[1] + 1.0)),
            p_ope=(p.ope_noise[1], p.ope_noise[0] * (p.ope_noise[1] + 1.0)),
            p_ret=(p.return_noise[1], p.return_noise[0] * (p.return_noise[1] + 1.0)),
            mean_std=p.mean_std,
            pooled_var=pooled,
            trust=self.trust if self.trust is not None and m > 0 else None,
            p_nugget=None if p.nugget is None else inverse_gamma_parameters(p.nugget),
            p_ope_bias=None if p.ope_bias is None else inverse_gamma_parameters(p.ope_bias),
        )

    def _theta(self, data: ObjectiveData) -> tuple[np.ndarray, dict]:
        h = self.hyperparameters()
        # The same dict read by kind: a float per scalar, a list per source for the vectors.
        scalar, vector = cast(dict[str, float], h), cast(dict[str, list[float]], h)
        theta = [scalar["mean"]]
        if isinstance(data.covariance, KernelCovariance):  # a custom kernel
            theta.extend(data.covariance.values().tolist())
        else:
            theta.extend([math.log(scalar["outputscale"]), math.log(scalar["lengthscale"])])
        theta.append(math.log(scalar["bias"]))
        if data.p_nugget is not None:
            theta.append(math.log(scalar["nugget"]))
        m = data.ope.shape[0]
        if data.fit_bias:
            theta.extend(np.log(np.asarray(vector["ope_bias"][:m])).tolist())
        if data.fit_ope:
            theta.extend(np.log(np.asarray(vector["ope_noise"][:m])).tolist())
        if data.fit_ret:
            theta.append(math.log(scalar["return_noise"]))
        if data.trust is not None:
            theta.extend(self._trust_block().tolist())
        fixed = {
            "ope_noise": np.asarray(vector["ope_noise"][:m]),
            "return_noise": h["return_noise"],
        }
        return np.asarray(theta, dtype=np.float64), fixed

    def _write_theta(self, theta: np.ndarray, data: ObjectiveData, fixed: dict) -> None:
        p = unpack(theta, data, fixed)
        bias_kernel = self.covar_module.kernels[1]
        with torch.no_grad():
            self.mean_module.constant.fill_(float(p["mean"]))
        if isinstance(data.covariance, KernelCovariance):  # a custom kernel
            data.covariance.write(p["kernel"])
        else:
            self._set("raw_outputscale", math.exp(p["kernel"][0]), self.kernel)
            self._set("raw_lengthscale", math.exp(p["kernel"][1]), self.distance_kernel)
        self._set("raw_constant", p["bias"], bias_kernel)
        if data.p_nugget is not None:
            self._set("raw_nugget", p["nugget"])
        if data.fit_bias:
            full = self.ope_bias.detach().clone()
            full[: data.ope.shape[0]] = torch.as_tensor(np.asarray(p["ope_bias"]))
            self._set("raw_ope_bias", full)
        if data.fit_ope:
            rho = torch.as_tensor(np.asarray(p["ope_noise"]), dtype=torch.float64)
            full = self.ope_noise.detach().clone()
            full[: rho.numel()] = rho
            self._set("raw_ope_noise", full)
        if data.fit_ret:
            self._set("raw_return_noise", float(p["return_noise"]))
        if data.trust is not None:
            self.trust_theta = torch.as_tensor(np.asarray(p["trust"]), dtype=torch.float64).clone()

    @staticmethod
    def pessimistic_mean(obs: PolicyObservations) -> float:
        """The lowest observed value (OPE or per-policy mean return), standardised."""
        centre, scale = obs.location_scale()
        vals = torch.cat([obs.ope[~torch.isnan(obs.ope)], obs.mean[obs.count > 0]])
        if vals.numel() == 0:
            return 0.0
        return (float(vals.min()) - centre) / scale

    def fit(
        self,
        obs: PolicyObservations,
        *,
        max_iter: int = 100,
        tolerance: float = 1e-6,
        ftol: float = 1e-6,
        warm_start: bool = True,
    ) -> float:
        """MAP fit of the hyper-parameters (L-BFGS-B), warm-started from their current values.

        The return-noise spread across policies (heteroscedastic noise) is
        fitted first by empirical Bayes, then the kernel, mean and noise
        hyper-parameters by maximising the log posterior.

        Args:
            obs: everything observed.
            max_iter: L-BFGS-B iterations at most.
            tolerance: projected-gradient tolerance (`gtol`).
            ftol: relative change of the log posterior at which the search stops.
                At 1e-6 (about 1e-4 on a log posterior of ~100) a warm-started
                refit takes a median 6 objective evaluations instead of 8 at
                scipy's 2.2e-9. At 1e-5 it took 4, but the refit after the
                first return stopped short: regret after one rollout on all 76
                released cartpole_swingup policies went from 1.64 to 2.12.
            warm_start: start from the current values; False starts from
                :meth:`reset_hyperparameters` at the observations' scale.

        Returns:
            The final log posterior (NaN when there is nothing to fit).
        """
        if not warm_start:
            self.reset_hyperparameters(obs.location_scale()[1])
        if obs.num_returns == 0 and obs.num_sources == 0:
            return float("nan")
        self._anchor = None
        with torch.no_grad():
            self.fit_units.copy_(torch.tensor(obs.location_scale(), dtype=torch.float64))
        self.fit_noise(obs)
        data = self._objective_data(obs, self.fit_subset(obs))
        median = self._median
        theta0, fixed = self._theta(data)
        lo_n, hi_n = math.log(1e-6), math.log(1e4)
        if self.mean_kind == "pessimistic":
            m_fix = self.pessimistic_mean(obs)
            theta0[0] = m_fix
            mean_bounds = (m_fix, m_fix)
        else:
            mean_bounds = (-20.0, 20.0)
        bounds: list[tuple[float | None, float | None]] = [mean_bounds]
        if self.is_custom_kernel:
            bounds += [(None, None)] * data.covariance.num_params  # raw: unconstrained
        else:
            bounds += [(lo_n, hi_n), (math.log(1e-3 * median), math.log(1e3 * median))]
        n_trust = 0 if data.trust is None else data.trust.num_params(self.num_policies)
        bounds += [(lo_n, hi_n)] * (len(theta0) - len(bounds) - n_trust)
        bounds += [(math.log(1e-4), math.log(1e4))] * n_trust  # log tau, log u_k
        lower = [-math.inf if b[0] is None else b[0] for b in bounds]
        upper = [math.inf if b[1] is None else b[1] for b in bounds]
        theta0 = np.clip(theta0, lower, upper)
        f0 = evaluate(theta0, data, fixed, want_grad=False)[0]
        res = minimize(
            evaluate,
            theta0,
            args=(data, fixed),
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": max_iter, "gtol": tolerance, "ftol": ftol, "maxcor": 10},
        )
        theta = res.x if np.isfinite(res.fun) and res.fun <= f0 else theta0
        self._write_theta(theta, data, fixed)
        if not data.fit_ret and not self.tie_noise:
            # No return yet: the MAP of the return noise is its prior mode.
            self._set("raw_return_noise", self.priors.return_noise[0])
        return -float(min(res.fun, f0)) if np.isfinite(res.fun) else -float(f0)
