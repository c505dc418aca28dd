"""The learned per-child object prior P(target | S) of seed 001 Section 4 (Eqs. 4-5).

S is a Gaussian mixture (diagonal covariances) over object appearance (U, V colour and log size),
trained by EM (with robust, Student-t-weighted means) on confirmed fixations only (joint attention
success, or a therapist's ``reward`` marker). With few samples the prior is shrunk toward uniform,
so it starts uniform and earns its influence.

The chosen objects are draws from pref(x) x (what the tables offered), so EM on them alone learns
the preference times the layouts' density. Each confirmed sample therefore also keeps the other
objects on the table at that moment, and the mixture's weights are refitted (after EM, from
uniform) by the conditional-logit likelihood of the choices, P(i | table) = pref(x_i) / sum_j
pref(x_j), with a symmetric Dirichlet(``PRIOR_ALPHA``) MAP prior that shrinks them toward equal.
Stored per child as JSON through a small ``PriorStore`` (the service store satisfies it);
version 1 (samples only) still loads, its samples just carry no table.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Protocol

import numpy as np

logger = logging.getLogger(__name__)

PRIOR_KEY = "object_prior"
_SCALE = np.array([0.05, 0.05, 0.25])  # feature units: UV chroma steps, log-size (~28 %)
_REG = np.array([3.0, 3.0, 2.0])  # variance floor per feature (U, V, log size), scaled units: EM stable on few samples
_T_NU = 5.0  # degrees of freedom of the robust (Student-t-weighted) means
PRIOR_EXPONENT = 1.0  # the power the fitted density enters the posterior with
PRIOR_ALPHA = 10.0  # symmetric Dirichlet MAP prior on the conditional-logit weights
_MAX_OTHERS = 24  # other objects kept per confirmed sample (a table holds ~10)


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


def fit_gmm(x: np.ndarray, *, components: int = 3, iterations: int = 80, seed: int = 0
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EM for a GMM over the appearance features (N, 3) with diagonal covariances plus the
    per-feature variance floor ``_REG``: (weights (C,), means (C, 3), covariances (C, 3, 3)).

    The means are robust: each sample also weighs (nu + 3) / (nu + its squared Mahalanobis
    distance) with nu = ``_T_NU``, as in a Student-t mixture's EM, so a stray pick (a colour
    the child rarely takes, chosen from a table without a better one) that the component must
    take cannot drag its mean; the variances and weights keep the plain responsibilities."""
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
    var = np.repeat((spread + _REG)[None], k, axis=0)
    w = np.full(k, 1.0 / k)
    prev = -np.inf
    for it in range(iterations):
        # diagonal covariances: the log density from the squared Mahalanobis distances, which the
        # robust mean update below weighs with too
        maha = np.sum((x[:, None] - mu[None]) ** 2 / var[None], axis=-1)  # (N, C)
        lp = -0.5 * (maha + np.log(var).sum(axis=1) + dim * np.log(2 * np.pi)) + np.log(w)
        m = lp.max(axis=1, keepdims=True)
        ll = float(np.sum(m[:, 0] + np.log(np.exp(lp - m).sum(axis=1))))
        r = np.exp(lp - m)
        r /= r.sum(axis=1, keepdims=True)
        nk = r.sum(axis=0) + 1e-9
        w = nk / n
        ru = r * ((_T_NU + dim) / (_T_NU + maha))
        mu = (ru.T @ x) / (ru.sum(axis=0)[:, None] + 1e-9)
        var = np.einsum("kn,kni->ki", r.T, (x[None] - mu[:, None]) ** 2) / nk[:, None] + _REG
        # the robust means make the step a fixed point, not a likelihood ascent: stop on no change
        if abs(ll - prev) < 1e-6 * abs(ll) and it > 5:
            break
        prev = ll
    return w, mu, _diag(var)


def _diag(var: np.ndarray) -> np.ndarray:
    """(C, D) variances -> (C, D, D) diagonal covariances."""
    return var[:, :, None] * np.eye(var.shape[1])[None]


def fit_choice_weights(chosen: np.ndarray, others: Sequence[np.ndarray], mu: np.ndarray, cov: np.ndarray,
                       *, alpha: float = PRIOR_ALPHA) -> np.ndarray | None:
    """Mixture weights maximising the conditional-logit likelihood of the choices (means, covariances
    fixed), times a symmetric Dirichlet(``alpha``) prior; from uniform. None if no choice had
    rivals (or the fit did not stay finite).

    ``chosen`` (T, 3) scaled features, ``others[t]`` (M_t, 3) the objects not chosen at trial t."""
    keep = [t for t in range(len(others)) if len(others[t])]
    if not keep:
        return None
    k = mu.shape[0]
    width = 1 + max(len(others[t]) for t in keep)
    x = np.zeros((len(keep), width, 3))
    valid = np.zeros((len(keep), width), dtype=bool)
    for row, t in enumerate(keep):  # pad the tables to one width; column 0 is the chosen object
        x[row, 0] = chosen[t]
        x[row, 1:1 + len(others[t])] = others[t]
        valid[row, :1 + len(others[t])] = True
    lnk = _logpdf(x.reshape(-1, 3), mu, cov).reshape(len(keep), width, k)
    lnk = np.where(valid[..., None], lnk, -np.inf)
    a = np.zeros(k)
    best = _choice_objective(a, lnk, alpha)
    for _ in range(30):  # damped Newton on the log-weights (~1.5 ms; scipy's L-BFGS took ~4x that)
        val, grad, hess = best
        # the objective is flat along a + c (one gauge direction): solve in the complement
        step = np.linalg.lstsq(hess - 1e-9 * np.eye(k), -grad, rcond=None)[0]
        step -= step.mean()
        if float(grad @ step) <= 0:  # not concave here: fall back to the gradient
            step = grad - grad.mean()
        t = 1.0
        while t > 1e-4:
            cand = _choice_objective(a + t * step, lnk, alpha)
            if cand[0] >= val - 1e-12:
                break
            t *= 0.5
        else:
            break
        a, best = a + t * step, cand
        if cand[0] - val < 1e-10 * max(1.0, abs(val)):
            break
    w = np.exp(a - a.max())
    w /= w.sum()
    return w if np.all(np.isfinite(w)) else None  # None: keep the EM weights


def _choice_objective(a: np.ndarray, lnk: np.ndarray, alpha: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Conditional-logit log-likelihood of column 0 of each table plus the Dirichlet term, with its
    gradient and Hessian in the log-weights ``a``; ``lnk`` (T, J, K) is -inf at padding."""
    k = a.shape[0]
    s = lnk + a
    m = np.max(s, axis=-1, keepdims=True)
    pad = ~np.isfinite(m)
    m = np.where(pad, 0.0, m)
    e = np.exp(s - m)
    tot = e.sum(axis=-1, keepdims=True)
    with np.errstate(divide="ignore"):
        lp = m[..., 0] + np.log(tot[..., 0])  # log pref (unnormalised) per object, -inf at padding
    resp = e / np.where(tot > 0, tot, 1.0)
    mt = lp.max(axis=1, keepdims=True)
    soft = np.exp(lp - mt)
    z = soft.sum(axis=1, keepdims=True)
    soft /= z
    ll = float(np.sum(lp[:, 0] - mt[:, 0] - np.log(z[:, 0])))
    mean_r = np.einsum("tj,tjk->tk", soft, resp)
    grad = np.sum(resp[:, 0] - mean_r, axis=0)
    r0 = resp[:, 0]
    # Hessian of log pref of the chosen minus that of the log-sum over the table (see the derivation
    # of a nested softmax): the rr^T terms cancel between the within- and between-object parts
    hess = np.diag(r0.sum(axis=0)) - r0.T @ r0 - np.diag(mean_r.sum(axis=0)) + mean_r.T @ mean_r
    w = np.exp(a - a.max())
    w /= w.sum()
    ll += alpha * float(np.log(w).sum())
    grad = grad + alpha * (1.0 - k * w)
    hess = hess - alpha * k * (np.diag(w) - np.outer(w, w))
    return ll, grad, hess


class ObjectPrior:
    """The learned prior of one child: confirmed samples with their tables, the mixture, shrinkage."""

    def __init__(self, *, components: int = 3, shrink_samples: float = 0.5, max_samples: int = 500,
                 exponent: float = PRIOR_EXPONENT, alpha: float = PRIOR_ALPHA) -> None:
        self.components = components
        self.exponent = exponent
        self.alpha = alpha
        self.shrink_samples = shrink_samples
        self.max_samples = max_samples
        self.samples: list[list[float]] = []
        self.others: list[list[list[float]]] = []  # per sample: the other objects on the table then
        self._model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def learn(self, mean_uv: tuple[float, float], size_mm: float, *,
              others: Sequence[tuple[tuple[float, float], float]] = ()) -> None:
        """Add one confirmed fixation's object appearance, with the (uv, size_mm) of the other
        objects on the table at that moment (they make the fit a choice model), and refit."""
        f = features(mean_uv, size_mm)
        if not np.all(np.isfinite(f)):
            logger.warning("prior: ignoring a confirmed sample with non-finite features %s", f.tolist())
            return
        rivals = [features(uv, sz) for uv, sz in others]
        rivals = [[float(v) for v in r] for r in rivals if np.all(np.isfinite(r))][:_MAX_OTHERS]
        self.samples.append([float(v) for v in f])
        self.others.append(rivals)
        self.samples = self.samples[-self.max_samples:]
        self.others = self.others[-self.max_samples:]
        self._refit()

    def _refit(self) -> None:
        """EM on the chosen objects (from uniform), then the weights by the choices' likelihood."""
        if not self.samples:
            self._model = None
            return
        x = np.array(self.samples)
        w, mu, cov = fit_gmm(x, components=self.components, seed=len(self.samples))
        w_choice = fit_choice_weights(x, [np.array(o).reshape(-1, 3) for o in self.others], mu, cov,
                                      alpha=self.alpha)
        self._model = (w if w_choice is None else w_choice, mu, cov)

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
        lp = _logpdf(np.nan_to_num(feats, nan=1e3), mu, cov) + np.log(np.maximum(w, 1e-300))
        m = lp.max(axis=1, keepdims=True)
        power = self.exponent if exponent is None else exponent
        log_dens = (m[:, 0] + np.log(np.exp(lp - m).sum(axis=1))) * power
        dens = np.exp(log_dens - log_dens.max())
        dens = dens / dens.sum() if dens.sum() > 0 else uniform
        lam = len(self.samples) / (len(self.samples) + self.shrink_samples)
        return lam * dens + (1 - lam) * uniform

    def to_json(self) -> str:
        return json.dumps({"version": 2, "components": self.components, "samples": self.samples,
                           "others": self.others})

    @staticmethod
    def from_json(text: str, *, where: str) -> "ObjectPrior":
        """Parse a stored prior (version 1 or 2); raises ValueError naming ``where`` on anything malformed."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{where}: not JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("version") not in (1, 2):
            raise ValueError(f"{where}: expected an object with version 1 or 2")
        samples = data.get("samples")
        comps = data.get("components", 3)
        if not isinstance(comps, int) or not 1 <= comps <= 10:
            raise ValueError(f"{where}.components: expected 1..10, got {comps!r}")
        arr = _triples(samples, where=f"{where}.samples")
        others = data.get("others") if data["version"] == 2 else None
        if others is None:
            others = [[] for _ in range(arr.shape[0])]  # version 1: samples without their tables
        if not isinstance(others, list) or len(others) != arr.shape[0]:
            raise ValueError(f"{where}.others: expected one list per sample ({arr.shape[0]})")
        prior = ObjectPrior(components=comps)
        prior.samples = arr.tolist()
        prior.others = [_triples(o, where=f"{where}.others[{i}]").tolist() for i, o in enumerate(others)]
        prior._refit()
        return prior


def _triples(value: object, *, where: str) -> np.ndarray:
    """A list of finite [u, v, size] feature triples as an (N, 3) array; ValueError otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a list of [u, v, size] triples") from None
    if arr.size and (arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr))):
        raise ValueError(f"{where}: expected finite [u, v, size] triples, got shape {arr.shape}")
    return arr.reshape(-1, 3)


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

    def learn(self, child_code: str | None, mean_uv: tuple[float, float], size_mm: float, *,
              others: Sequence[tuple[tuple[float, float], float]] = ()) -> None:
        """A confirmed fixation on (mean_uv, size_mm), with the other objects on the table then."""
        prior = self.get(child_code)
        prior.learn(mean_uv, size_mm, others=others)
        if self.store is not None and child_code:
            self.store.set_child_param(child_code, PRIOR_KEY, prior.to_json())
