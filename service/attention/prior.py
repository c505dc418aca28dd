"""The learned per-child object prior P(target | S) of seed 001 Section 4 (Eqs. 4-5).

S is a Gaussian mixture over object appearance (U, V colour and log size), trained by EM on
confirmed fixations only (joint attention success, or a therapist's ``reward`` marker). With few
samples the prior is shrunk toward uniform, so it starts uniform and earns its influence.
Stored per child as JSON through a small ``PriorStore`` (the service store satisfies it).
"""

from __future__ import annotations

import json
import logging
from typing import Protocol

import numpy as np

logger = logging.getLogger(__name__)

PRIOR_KEY = "object_prior"
_SCALE = np.array([0.05, 0.05, 0.25])  # feature units: UV chroma steps, log-size (~28 %)
# covariance floor in scaled units, keeps EM stable on few samples, and the power the fitted density
# enters the posterior with (with <= 20 confirmed samples the mixture's ratios between objects are
# over-confident). Tuned on seeds 101-104 only (bench/attention_trials.py reports seeds 0-4), at seed
# 002 noise, first try over trials 16-20 / ceiling on 101 / 102 / 103 / 104: floor 3 and exponent 1
# (the first waves) 0.858 / 0.894 / 0.884 / 0.881; floor 3, exponent 0.6: 0.866 / 0.913 / 0.907 / 0.883;
# floor 2, exponent 0.5 (shipped) 0.885 / 0.925 / 0.917 / 0.891; 5 components instead of 3 the same.
# Earlier (101 only): floor 1 0.87, 5 0.87, 8 0.72. Not better on 101-102: Normal-inverse-Wishart
# MAP-EM with Student-t predictives (scale 0.5-8), kernel densities of the chosen objects or of
# the ratio chosen / seen, and an exponent chosen per child from its own past choices (prequential).
_REG = 2.0
PRIOR_EXPONENT = 0.5


class PriorStore(Protocol):
    """What the prior needs from the store (``service/store`` ``Store`` satisfies it)."""

    def get_child_param(self, code: str, key: str) -> str | None: ...

    def set_child_param(self, code: str, key: str, value_json: str) -> None: ...


def features(mean_uv: tuple[float, float], size_mm: float) -> np.ndarray:
    """Scaled appearance features (U, V, log size) of one object."""
    return np.array([mean_uv[0], mean_uv[1], np.log(max(size_mm, 1.0))]) / _SCALE


def _logpdf(x: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Log density of N(mu, cov) at rows of x, per component: (N, C)."""
    out = np.empty((x.shape[0], mu.shape[0]))
    for c in range(mu.shape[0]):  # C <= a few components
        L = np.linalg.cholesky(cov[c])
        z = np.linalg.solve(L, (x - mu[c]).T)
        out[:, c] = -0.5 * np.sum(z * z, axis=0) - np.log(np.diag(L)).sum() - 0.5 * x.shape[1] * np.log(2 * np.pi)
    return out


def fit_gmm(x: np.ndarray, *, components: int = 3, iterations: int = 60, seed: int = 0
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EM for a full-covariance GMM: (weights (C,), means (C, D), covariances (C, D, D))."""
    x = np.asarray(x, dtype=np.float64)
    n, dim = x.shape
    k = max(1, min(components, n))
    rng = np.random.default_rng(seed)
    # farthest-point initialisation: a random sample, then each next the one farthest from the chosen
    idx = [int(rng.integers(n))]
    for _ in range(1, k):
        d2 = np.min(((x[:, None] - x[idx][None]) ** 2).sum(-1), axis=1)
        idx.append(int(np.argmax(d2)))
    mu = x[idx].copy()
    spread = float(np.mean(np.var(x, axis=0))) / k if n > 1 else 1.0
    cov = np.repeat((np.eye(dim) * (spread + _REG))[None], k, axis=0)
    w = np.full(k, 1.0 / k)
    prev = -np.inf
    for _ in range(iterations):
        lp = _logpdf(x, mu, cov) + np.log(w)
        m = lp.max(axis=1, keepdims=True)
        ll = float(np.sum(m[:, 0] + np.log(np.exp(lp - m).sum(axis=1))))
        r = np.exp(lp - m)
        r /= r.sum(axis=1, keepdims=True)
        nk = r.sum(axis=0) + 1e-9
        w = nk / n
        mu = (r.T @ x) / nk[:, None]
        diff = x[None] - mu[:, None]
        cov = np.einsum("kn,kni,knj->kij", r.T, diff, diff) / nk[:, None, None] + np.eye(dim) * _REG
        if ll - prev < 1e-6 * abs(ll):
            break
        prev = ll
    return w, mu, cov


class ObjectPrior:
    """The learned prior of one child: samples, the fitted mixture, shrinkage to uniform."""

    def __init__(self, *, components: int = 3, shrink_samples: float = 0.5, max_samples: int = 500,
                 exponent: float = PRIOR_EXPONENT) -> None:
        self.components = components
        self.exponent = exponent
        self.shrink_samples = shrink_samples
        self.max_samples = max_samples
        self.samples: list[list[float]] = []
        self._model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def learn(self, mean_uv: tuple[float, float], size_mm: float) -> None:
        """Add one confirmed fixation's object appearance and refit."""
        f = features(mean_uv, size_mm)
        if not np.all(np.isfinite(f)):
            logger.warning("prior: ignoring a confirmed sample with non-finite features %s", f.tolist())
            return
        self.samples.append([float(v) for v in f])
        self.samples = self.samples[-self.max_samples:]
        self._model = fit_gmm(np.array(self.samples), components=self.components, seed=len(self.samples))

    def probabilities(self, feats: np.ndarray, *, exponent: float | None = None) -> np.ndarray:
        """P(target = j | S) over the given objects' scaled features (N, 3); sums to 1.

        ``exponent`` overrides the instance's power of the density (1 = the plain mixture)."""
        feats = np.asarray(feats, dtype=np.float64).reshape(-1, 3)
        n = feats.shape[0]
        if n == 0:
            return np.zeros(0)
        uniform = np.full(n, 1.0 / n)
        if self._model is None:
            return uniform
        w, mu, cov = self._model
        lp = _logpdf(np.nan_to_num(feats, nan=1e3), mu, cov) + np.log(w)
        m = lp.max(axis=1, keepdims=True)
        power = self.exponent if exponent is None else exponent
        log_dens = (m[:, 0] + np.log(np.exp(lp - m).sum(axis=1))) * power
        dens = np.exp(log_dens - log_dens.max())
        dens = dens / dens.sum() if dens.sum() > 0 else uniform
        lam = len(self.samples) / (len(self.samples) + self.shrink_samples)
        return lam * dens + (1 - lam) * uniform

    def to_json(self) -> str:
        return json.dumps({"version": 1, "components": self.components, "samples": self.samples})

    @staticmethod
    def from_json(text: str, *, where: str) -> "ObjectPrior":
        """Parse a stored prior; raises ValueError naming ``where`` on anything malformed."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{where}: not JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("version") != 1:
            raise ValueError(f"{where}: expected an object with version 1")
        samples = data.get("samples")
        comps = data.get("components", 3)
        if not isinstance(comps, int) or not 1 <= comps <= 10:
            raise ValueError(f"{where}.components: expected 1..10, got {comps!r}")
        try:
            arr = np.asarray(samples, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{where}.samples: expected a list of [u, v, size] triples") from None
        if arr.size and (arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr))):
            raise ValueError(f"{where}.samples: expected finite [u, v, size] triples, got shape {arr.shape}")
        prior = ObjectPrior(components=comps)
        prior.samples = arr.reshape(-1, 3).tolist()
        if prior.samples:
            prior._model = fit_gmm(arr.reshape(-1, 3), components=comps, seed=len(prior.samples))
        return prior


class PriorBook:
    """Per-child priors, loaded lazily from a ``PriorStore``; a corrupt one is reported and reset."""

    def __init__(self, store: PriorStore | None = None, *, components: int = 3) -> None:
        self.store = store
        self.components = components
        self._priors: dict[str, ObjectPrior] = {}
        self.problems: list[str] = []

    def get(self, child_code: str | None) -> ObjectPrior:
        code = child_code or "_anonymous"
        if code in self._priors:
            return self._priors[code]
        prior = ObjectPrior(components=self.components)
        if self.store is not None and child_code:
            text = self.store.get_child_param(child_code, PRIOR_KEY)
            if text is not None:
                try:
                    prior = ObjectPrior.from_json(text, where=f"child {child_code} param {PRIOR_KEY}")
                except ValueError as exc:
                    msg = f"{exc}; reset to uniform"
                    logger.error("corrupt stored prior: %s", msg)
                    self.problems.append(msg)
                    self.store.set_child_param(child_code, PRIOR_KEY, prior.to_json())
        self._priors[code] = prior
        return prior

    def learn(self, child_code: str | None, mean_uv: tuple[float, float], size_mm: float) -> None:
        prior = self.get(child_code)
        prior.learn(mean_uv, size_mm)
        if self.store is not None and child_code:
            self.store.set_child_param(child_code, PRIOR_KEY, prior.to_json())
