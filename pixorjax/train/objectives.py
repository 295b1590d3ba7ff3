"""The training objectives of the learned ray embedding (:mod:`pixorjax.train.metric`).

Every objective is one small interface (:class:`Objective`): ``data`` precomputes what its
batches draw from (device arrays, built once per training set), ``batch`` draws one batch
from a PRNG key (pure jnp, traced inside the jitted step) and ``loss`` scores the model
on it (pure jnp). The training loop (``metric._fit``) knows nothing else.

* ``distill``: the latent regresses the teacher's first ``latent`` principal components.
* ``pairwise``: stress on the square roots of the squared distances of random pairs.
* ``stress``: the log-ratio stress of the squared latent distances against the target's,
  ``(log(d_z + eps) - log(d_y + eps))^2`` over the pairs of a batch, so that near
  neighbours, what k-means at a small budget has to tell apart, weigh as much as far
  pairs. A batch is ``B / (n + 1)`` anchors and ``n`` near neighbours of each (under the
  first 64 TFs of the bank); its target is the mean over ``step_tfs`` TFs drawn from a bank
  of ``bank_tfs`` TFs whose weighted contributions were computed once on the training rays.
* ``decoder``: a TF-conditioned decoder (:class:`~pixorjax.nets.metric.TFDecoder`): from
  the latent and a code of one TF (each group's mean opacity in ``tf_code_bins`` value
  bins) it predicts the ray's weighted Eq. 2 contributions and opacity under that TF, the
  loss their squared error relative to the target's energy. The latent must then hold
  everything about the ray that any TF can see (the paper's OpNet gets per-sample alphas
  instead, so its latent never has to).
* ``stress+decoder``: the sum, the decoder's term weighed by ``decoder_weight``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.cluster.kmeans import sq_distances

LOG_EPS = 1e-5  # floor of the squared distances in the log-ratio stress (contributions in [0, 1])
REFERENCE_TFS = 64  # bank TFs whose features pick each anchor's near neighbours


@dataclasses.dataclass(frozen=True)
class Objective:
    """One training objective: ``data(arrays, cfg) -> dict``, ``batch(data, key, cfg) ->
    pytree``, ``loss(model, batch, cfg) -> float32 scalar`` (``cfg`` a MetricConfig);
    ``bank`` says whether ``arrays`` must hold the bank of per-TF contributions (else the
    teacher features)."""

    name: str
    data: Callable
    batch: Callable
    loss: Callable
    bank: bool


def sqdist(a):
    """float32, the squared Euclidean distances of the rows of ``a`` [B, D], [B, B]."""
    return sq_distances(a, a)


def _off_mean(r):
    off = 1.0 - jnp.eye(r.shape[0], dtype=r.dtype)
    return jnp.sum(off * r) / jnp.sum(off)


def log_stress(dz, dy, eps: float = LOG_EPS):
    """float32, the mean over the off-diagonal pairs of ``(log(dz + eps) - log(dy + eps))^2``
    for squared distances ``dz``, ``dy`` [B, B]."""
    return _off_mean((jnp.log(dz + eps) - jnp.log(dy + eps)) ** 2)


def relative_error(pred, target):
    """float32, ``sum (pred - target)^2 / sum target^2`` (unitless)."""
    return jnp.sum((pred - target) ** 2) / jnp.maximum(jnp.sum(target * target), 1e-12)


# --------------------------------------------------------------------------- teacher rows

def _rows_data(arrays, cfg):
    return {"x": jnp.asarray(arrays["desc"]), "y": jnp.asarray(arrays["target"])}


def _rows_batch(data, key, cfg):
    n = data["x"].shape[0]
    idx = jax.random.choice(key, n, (min(cfg.optim.batch, n),), replace=False)
    return data["x"][idx], data["y"][idx]


def _distill_loss(model, batch, cfg):
    x, y = batch
    return jnp.mean(jnp.sum((model(x) - y) ** 2, axis=-1))


def _pairwise_loss(model, batch, cfg):
    x, y = batch
    eps = 1e-6
    return _off_mean((jnp.sqrt(sqdist(model(x)) + eps) - jnp.sqrt(sqdist(y) + eps)) ** 2)


# --------------------------------------------------------------------------- the TF bank

def neighbours(features: np.ndarray, count: int, seed: int) -> np.ndarray:
    """int32, the ``count`` nearest other rows of each row of ``features`` [N, D] (after a
    PCA to at most 64 dimensions, which keeps the near-neighbour order of these low-rank
    features and makes the search cheap), [N, count]."""
    from sklearn.decomposition import PCA
    from sklearn.neighbors import NearestNeighbors

    n = features.shape[0]
    count = max(1, min(count, n - 1))
    d = min(64, features.shape[1], n)
    z = PCA(n_components=d, random_state=seed).fit_transform(features) if d < features.shape[1] \
        else features
    _, idx = NearestNeighbors(n_neighbors=count + 1).fit(z).kneighbors(z)
    return idx[:, 1:].astype(np.int32)


def _bank_data(arrays, cfg):
    bank = arrays["bank"]  # [N, P, m + 1]
    if cfg.objective.neighbours:  # each ray's 4 * neighbours nearest, a batch draws some
        near = neighbours(bank[:, :REFERENCE_TFS].reshape(bank.shape[0], -1),
                          4 * cfg.objective.neighbours, cfg.optim.seed)
    else:
        near = np.zeros((bank.shape[0], 1), np.int32)
    return {"x": jnp.asarray(arrays["desc"]), "bank": jnp.asarray(bank),
            "code": jnp.asarray(arrays["code"]), "near": jnp.asarray(near)}


def _bank_batch(data, key, cfg):
    """Anchors and near neighbours of each, and ``step_tfs`` TFs of the bank."""
    n, p = data["bank"].shape[:2]
    k_a, k_n, k_t = jax.random.split(key, 3)
    per = cfg.objective.neighbours + 1
    anchors = jax.random.choice(k_a, n, (max(1, min(n, cfg.optim.batch // per)),),
                                replace=False)
    if cfg.objective.neighbours:
        pick = jax.random.randint(k_n, (anchors.shape[0], cfg.objective.neighbours), 0,
                                  data["near"].shape[1])
        near = jnp.take_along_axis(data["near"][anchors], pick, axis=1).reshape(-1)
        idx = jnp.concatenate([anchors, near])
    else:
        idx = anchors
    sel = jax.random.randint(k_t, (cfg.objective.step_tfs,), 0, p)
    return {"x": data["x"][idx], "y": data["bank"][idx[:, None], sel[None, :]],
            "code": data["code"][sel]}


def _stress_loss(model, batch, cfg):
    y = batch["y"]  # [B, T, m + 1]: the target is the mean over the T TFs
    dy = sqdist(y.reshape(y.shape[0], -1) / math.sqrt(y.shape[1]))
    return log_stress(sqdist(model(batch["x"])), dy)


def _reconstruction(model, z, batch, cfg):
    t = cfg.objective.decoder_tfs  # the first t of the batch's TFs (drawn at random)
    return relative_error(model.decode(z, batch["code"][:t]), batch["y"][:, :t])


def _decoder_loss(model, batch, cfg):
    return _reconstruction(model, model(batch["x"]), batch, cfg)


def _both_loss(model, batch, cfg):
    z = model(batch["x"])
    y = batch["y"]
    stress = log_stress(sqdist(z), sqdist(y.reshape(y.shape[0], -1) / math.sqrt(y.shape[1])))
    return stress + cfg.objective.decoder_weight * _reconstruction(model, z, batch, cfg)


OBJECTIVES = {
    "distill": Objective("distill", _rows_data, _rows_batch, _distill_loss, bank=False),
    "pairwise": Objective("pairwise", _rows_data, _rows_batch, _pairwise_loss, bank=False),
    "stress": Objective("stress", _bank_data, _bank_batch, _stress_loss, bank=True),
    "decoder": Objective("decoder", _bank_data, _bank_batch, _decoder_loss, bank=True),
    "stress+decoder": Objective("stress+decoder", _bank_data, _bank_batch, _both_loss,
                                bank=True),
}
DECODER_OBJECTIVES = ("decoder", "stress+decoder")
