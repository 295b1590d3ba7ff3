"""Data-parallel training and the k-means over 8 devices against one device."""

import jax
import numpy as np
import pytest
from flax import nnx

import pixorjax as pj
from pixorjax.cluster import clustering as cluster
from pixorjax.nets.pixornet import ModelConfig
from pixorjax.renderer.mesh import device_mesh
from pixorjax.train import checkpoints, loop
from pixorjax.train import patterns as data
from pixorjax.train import pixornet as train


@pytest.fixture(scope="module")
def setup():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    pool = data.collect_patterns(vol, pal, data.PatternConfig(views=2, size=10))
    mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1], widths=(8, 8, 16),
                       opnet_widths=(16, 16))
    cfg = train.TrainConfig(num_cases=400, batch=80, epochs=2, patience=100, seed=3)
    return pool, mcfg, cfg, checkpoints.scene_metadata(vol, pal, 1.0)


def _leaves(model):
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model))]


def test_data_parallel_training_equals_one_device(setup):
    """The same steps on 8 devices (each batch of 80 cases split 10 per device; the
    validation batches of 40 too): the same weights and losses up to float rounding."""
    pool, mcfg, cfg, meta = setup
    one, hist_one = train.train(pool, mcfg, cfg, metadata=meta,
                                options=loop.RunOptions(progress=False))
    many, hist_many = train.train(pool, mcfg, cfg, metadata=meta,
                                  options=loop.RunOptions(progress=False, mesh=device_mesh()))
    for a, b in zip(hist_one, hist_many, strict=True):
        assert abs(a["train_loss"] - b["train_loss"]) <= 1e-5 * max(1.0, a["train_loss"])
        assert abs(a["val_loss"] - b["val_loss"]) <= 1e-5 * max(1.0, a["val_loss"])
    assert hist_one[-1]["train_loss"] < hist_one[0]["train_loss"]  # it trained
    assert all(len(x.sharding.device_set) == 8 for x in jax.tree.leaves(nnx.state(many)))
    for a, b in zip(_leaves(one), _leaves(many), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)


def _blobs(n_per=128, k=8, dim=5, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, dim)) * 10
    x = np.concatenate([c + rng.normal(size=(n_per, dim)) * 0.3 for c in centres])
    return x.astype(np.float32), np.ones(len(x), np.float32)


@pytest.mark.parametrize("batch", [2, 16])
def test_sharded_kmeans_equals_one_device(batch):
    """Rows split over 8 devices: the same seeding draws, labels and centres as one
    device on blobs, and the same inertia within 1% on continuous data."""
    from pixorjax.cluster.kmeans import KMeansConfig, make_kmeans_fn

    cfg = KMeansConfig(seed_batch=batch, max_iter=20)
    one, many = make_kmeans_fn(16, cfg), make_kmeans_fn(16, cfg, mesh=device_mesh())
    key = jax.random.key(5)
    x, w = _blobs()
    lab, cen, inertia, iters = many(x, w, 8, key)
    ref_lab, ref_cen, ref_inertia, ref_iters = one(x, w, 8, key)
    np.testing.assert_array_equal(np.asarray(lab), np.asarray(ref_lab))
    np.testing.assert_allclose(np.asarray(cen), np.asarray(ref_cen), rtol=0, atol=1e-5)
    assert int(iters) == int(ref_iters)
    assert abs(float(inertia) - float(ref_inertia)) <= 1e-5 * float(ref_inertia)
    rng = np.random.default_rng(1)
    xc = rng.normal(size=(2048, 6)).astype(np.float32)
    wc = np.ones(2048, np.float32)
    a, b = float(many(xc, wc, 13, key)[2]), float(one(xc, wc, 13, key)[2])
    assert abs(a - b) <= 1e-2 * b


def test_sharded_kmeans_one_seed_a_round_finds_the_blobs():
    """seed_batch 1 on a mesh seeds in rounds of one (D^2 sampling by Gumbel top-1): the
    partition of the 8 blobs that classic k-means++ on one device finds."""
    from pixorjax.cluster.kmeans import KMeansConfig, make_kmeans_fn

    cfg = KMeansConfig(seed_batch=1, max_iter=20)
    x, w = _blobs(seed=3)
    lab = np.asarray(make_kmeans_fn(16, cfg, mesh=device_mesh())(x, w, 8, jax.random.key(0))[0])
    ref = np.asarray(make_kmeans_fn(16, cfg)(x, w, 8, jax.random.key(0))[0])
    pairs = set(zip(lab.tolist(), ref.tolist(), strict=True))
    assert len(pairs) == 8 == len(set(lab.tolist()))


def test_sharded_lloyd_relocates_empty_clusters_as_one_device():
    """An assignment leaving clusters empty: the sharded update takes the same farthest
    rows (gathered from every device) as the one-device update."""
    from jax.sharding import PartitionSpec as P

    from pixorjax.cluster.kmeans import _means

    rng = np.random.default_rng(2)
    x = rng.normal(size=(64, 3)).astype(np.float32)
    w = np.ones(64, np.float32)
    w[5] = 0.0  # padding: never taken
    centers = rng.normal(size=(6, 3)).astype(np.float32)
    lab = rng.choice([0, 1, 3, 4], size=64).astype(np.int32)  # 2 and 5 empty
    dist = np.sum((x - centers[lab]) ** 2, axis=1).astype(np.float32)
    dist[5] = 1e9
    active = np.ones(6, bool)
    ref = _means(x, w, lab, dist, centers, active)
    mesh = device_mesh()
    fn = jax.jit(jax.shard_map(lambda x, w, lab, dist, c, a: _means(x, w, lab, dist, c, a, "d"),
                               mesh=mesh, in_specs=(P("d"),) * 4 + (P(), P()), out_specs=P(),
                               check_vma=False))
    out = fn(x, w, lab, dist, centers, active)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=0, atol=1e-6)
    assert not np.allclose(np.asarray(ref)[2], centers[2])  # it did relocate


def test_kmeans_wrapper_pads_rows_for_the_mesh():
    """1001 rows (no multiple of 8) through kmeans(): padded for the mesh, the same labels
    as one device."""
    from pixorjax.cluster.kmeans import KMeansConfig, kmeans

    x, w = _blobs(n_per=143, k=7, seed=4)
    cfg = KMeansConfig(seed_batch=4, max_iter=10)
    lab, _, inertia, _ = kmeans(x, w, 7, jax.random.key(2), cfg, mesh=device_mesh())
    ref, _, ref_inertia, _ = kmeans(x, w, 7, jax.random.key(2), cfg)
    assert lab.shape == (1001,)
    np.testing.assert_array_equal(lab, ref)
    assert abs(inertia - ref_inertia) <= 1e-5 * ref_inertia


def test_cluster_rays_over_the_mesh_is_the_one_device_clustering():
    """cluster_rays with the "jax" k-means and a mesh: the same clusters and
    representatives as on one device (deduplicated, weighted rows split over 8 devices)."""
    x, _ = _blobs(n_per=90, k=6, seed=7)
    x = np.concatenate([x, x[:50]])  # duplicates: weighted rows
    km = cluster.KMeansSettings("jax", max_iter=10, seed_batch=4)
    one = cluster.cluster_rays(x, 6, km, seed=1)
    many = cluster.cluster_rays(x, 6, km, seed=1, mesh=device_mesh())
    np.testing.assert_array_equal(np.asarray(many.labels), np.asarray(one.labels))
    np.testing.assert_array_equal(np.asarray(many.representative),
                                  np.asarray(one.representative))
    with pytest.raises(ValueError, match="only the 'jax' k-means runs over devices"):
        cluster.cluster_rays(x, 6, kmeans=cluster.KMeansSettings("kmeans"), mesh=device_mesh())
