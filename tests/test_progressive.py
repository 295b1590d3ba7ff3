"""Progressive re-rendering (pixorjax.apps.progressive): the cluster image first, rays made
exact in the estimator's order, the exact image at the end; budgets and estimates."""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.apps import progressive as P
from pixorjax.core.tf_families import family_tf

SIZE = 24


@pytest.fixture(scope="module")
def viewer():
    vol = pj.load_volume("scene:tooth?resolution=32")
    v = pj.Viewer(vol)
    v.view(pj.Camera.orbit(30, 20, 4.0, size=(SIZE, SIZE)))
    return v


@pytest.fixture(scope="module")
def tfs(viewer):
    return {"random": pj.random_tf(jax.random.key(1), viewer.palette),
            "gaussian": family_tf("gaussian", jax.random.key(2), viewer.palette)}


@pytest.mark.parametrize("estimator", sorted(P.ESTIMATORS))
@pytest.mark.parametrize("family", ["random", "gaussian"])
def test_full_refinement_is_the_exact_image(viewer, tfs, estimator, family):
    tf = tfs[family]
    exact = viewer.exact(tf)
    steps = list(viewer.refine(tf, estimator=estimator))
    assert np.array_equal(steps[0].image, steps[-1].image)  # one buffer, written in place
    first = viewer.render(tf)
    last = steps[-1]
    assert last.done and last.rays_refined == last.rays and last.estimated_psnr == np.inf
    np.testing.assert_allclose(last.image, exact, atol=1e-5)
    assert np.abs(first - exact).max() > 1e-3  # the cluster image was not exact already
    counts = [s.rays_refined for s in steps]
    assert counts[0] == 0 and all(a < b for a, b in itertools.pairwise(counts))
    batches = np.diff(counts[1:])  # after the first batch, each doubles (the last: the rest)
    assert all(b == 2 * a for a, b in itertools.pairwise(batches[:-1]))


def test_the_first_step_is_the_cluster_image(viewer, tfs):
    tf = tfs["gaussian"]
    step = next(viewer.refine(tf))
    np.testing.assert_array_equal(step.image, viewer.render(tf))
    assert step.rays_refined == 0 and step.estimated_psnr is None


def test_any_order_ends_at_the_same_image(viewer, tfs):
    tf = tfs["gaussian"]
    finals = [viewer.render(tf, P.Budget(), estimator=e, seed=s, steps=n).image.copy()
              for e, s, n in [("random", 0, 3), ("random", 7, 16), ("check", 1, 5)]]
    for other in finals[1:]:
        np.testing.assert_array_equal(other, finals[0])


def test_each_step_writes_the_exact_value_of_the_rays_it_refined(viewer, tfs):
    tf = tfs["gaussian"]
    exact = viewer.exact(tf).reshape(-1, 4)
    first = viewer.render(tf).reshape(-1, 4)
    pixels = viewer.current.index
    for step in viewer.refine(tf, estimator="check", steps=4):
        img = step.image.reshape(-1, 4)
        now_exact = np.all(np.abs(img[pixels] - exact[pixels]) < 1e-5, axis=1)
        unchanged = np.all(img[pixels] == first[pixels], axis=1)
        assert np.all(now_exact | unchanged)
        assert now_exact.sum() >= step.rays_refined


def test_a_ray_budget_is_met_exactly(viewer, tfs):
    for rays in (0, 1, 37, 10**9):
        step = viewer.render(tfs["random"], P.Budget(rays=rays))
        assert step.rays_refined == min(rays, step.rays)


def test_a_time_budget_ends_within_one_batch(viewer, tfs):
    ticks = itertools.count()
    inputs = viewer.current.refine_inputs()
    tf = tfs["random"]
    steps = list(P.refine(inputs, tf, lambda: viewer.render(tf), budget=P.Budget(seconds=3),
                          steps=10, clock=lambda: float(next(ticks))))
    # the fake clock ticks once per step: the refinement stops at the first step at 3 s
    assert [s.elapsed_s for s in steps][-1] == 3.0 and not steps[-1].done


def test_a_target_psnr_stops_once_estimated(viewer, tfs):
    steps = list(viewer.refine(tfs["random"], P.Budget(target_psnr=45.0), steps=20))
    assert steps[-1].estimated_psnr >= 45.0 or steps[-1].done
    assert all(s.estimated_psnr is None or s.estimated_psnr < 45.0 for s in steps[:-1])


def test_a_fraction_budget_uses_the_measured_frame(viewer, tfs):
    frame = viewer.frame_time(tfs["random"])
    assert frame > 0 and viewer.frame_time(tfs["random"]) == frame  # measured once
    assert P.Budget(fraction=0.5).with_frame(2.0) == P.Budget(seconds=1.0)
    assert P.Budget(seconds=0.5, fraction=0.5).with_frame(2.0).seconds == 0.5
    step = viewer.render(tfs["random"], P.Budget(fraction=100.0))
    assert step.done


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"seconds": -1}, "budget seconds"), ({"seconds": 0}, "budget seconds"),
    ({"fraction": float("nan")}, "budget fraction"), ({"rays": -1}, "budget rays"),
    ({"rays": 2.5}, "budget rays"), ({"target_psnr": float("nan")}, "budget target_psnr"),
    ({"target_psnr": "40"}, "budget target_psnr"),
])
def test_bad_budgets_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        P.Budget(**kwargs)


def test_bad_refinement_arguments_are_named(viewer, tfs):
    with pytest.raises(ValueError, match="estimator must be one of"):
        next(viewer.refine(tfs["random"], estimator="oracle"))
    with pytest.raises(ValueError, match="steps must be"):
        next(viewer.refine(tfs["random"], steps=0))
    with pytest.raises(ValueError, match="prior must be"):
        P.CheckRays(prior=-1.0)
    with pytest.raises(TypeError, match="budget must be a pixorjax Budget"):
        viewer.refine(tfs["random"], {"rays": 3})
    other = pj.random_tf(jax.random.key(0), pj.default_palette(viewer.volume, 3))
    with pytest.raises(ValueError, match="tf has 3 colour groups"):
        viewer.refine(other)
    with pytest.raises(ValueError, match="need a budget"):
        viewer.render(tfs["random"], estimator="check")


# --------------------------------------------------------------------------- estimators

def _state(labels, error, refined):
    labels = np.asarray(labels)
    return P.RefineState(labels=labels, num_clusters=int(labels.max()) + 1,
                         refined=np.asarray(refined, bool), error=np.asarray(error, float),
                         num_pixels=100)


def test_a_cluster_of_identical_members_has_no_estimated_error():
    # cluster 0: members identical to their representative (error 0 when checked);
    # cluster 1: two distinct members (the checked one is wrong by 0.5)
    state = _state([0, 0, 0, 1, 1], [0, 0, 0, 0.5, 0], [1, 0, 0, 1, 0])
    est = P.CheckRays(prior=0.0)
    assert est.per_ray(state).tolist() == [0.0, 0.5]
    assert est.remaining(state) == pytest.approx(0.5)  # one unrefined ray of cluster 1
    order = est.order(state, np.random.default_rng(0))
    assert order[0] == 4 and sorted(order[1:]) == [1, 2]  # the wrong cluster first
    assert P.RandomOrder().remaining(state) == pytest.approx(0.25 * 3)
    # the default shrinks each cluster's mean toward the mean of all refined rays (0.25)
    # by one ray's weight: (0 + 0.25) / 2 and (0.5 + 0.25) / 2
    shrunk = P.CheckRays()
    assert shrunk.per_ray(state).tolist() == pytest.approx([0.125, 0.375])
    assert shrunk.remaining(state) == pytest.approx(2 * 0.125 + 0.375)
    assert shrunk.order(state, np.random.default_rng(0))[0] == 4
    # a cluster found right again and again tends to 0
    state = _state([0] * 9 + [1], [0] * 9 + [0.5], [1] * 8 + [0, 1])
    assert shrunk.per_ray(state)[0] == pytest.approx((0.5 / 9) / 9)


def test_check_rays_draw_the_asked_number_of_members_of_every_cluster():
    labels = np.repeat(np.arange(5), [1, 2, 3, 10, 4])
    state = _state(labels, np.zeros(labels.size), np.zeros(labels.size))
    rng = np.random.default_rng(0)
    for checks in (1, 2, 3):
        rows = P.CheckRays(checks).first(state, rng)
        assert np.bincount(labels[rows], minlength=5).tolist() == [
            min(checks, n) for n in (1, 2, 3, 10, 4)]
        assert rows.size == np.unique(rows).size


def test_the_estimate_follows_the_true_error_on_a_planted_view(viewer, tfs):
    """On a view whose cluster image is wrong only in one cluster (planted), the check
    estimator refines that cluster first and its estimate is the true PSNR."""
    tf = tfs["random"]
    cv = viewer.current
    exact = viewer.exact(tf)
    planted = exact.copy().reshape(-1, 4)
    bad = cv.labels == np.bincount(cv.labels).argmax()
    planted[cv.index[bad]] += 0.25
    planted = planted.reshape(exact.shape)
    steps, true = [], []
    for step in P.refine(cv.refine_inputs(), tf, lambda: planted,
                         estimator=P.CheckRays(prior=0.0), steps=cv.labels.size):
        steps.append(step)
        true.append(pj.psnr(exact, step.image))  # the buffer changes at the next step
    checked = steps[1].rays_refined  # one check ray per cluster
    assert steps[1].estimated_psnr == pytest.approx(true[1], abs=0.01)
    # the next batches are the rays of the planted cluster, one by one, until none is left
    left = int(bad.sum()) - 1
    assert steps[1 + left].rays_refined == checked + left
    assert true[left] < np.inf and true[1 + left] == np.inf
    assert steps[1 + left].estimated_psnr == np.inf or steps[1 + left].estimated_psnr > 100


# --------------------------------------------------------------------------- error bounds

def test_sample_opacity_bounds_bracket_every_sample(tfs):
    from pixorjax.core.tf import classify, group_ids, opacity_bounds, sample_opacity_bounds

    values = jax.random.uniform(jax.random.key(5), (4000,), minval=-0.1, maxval=1.1)
    for tf in tfs.values():
        for step in (1.0, 0.5):
            lo, hi = sample_opacity_bounds(values, tf, step)
            _, alpha = classify(values, tf, step)
            assert np.all(np.asarray(lo) <= np.asarray(alpha) + 1e-6)
            assert np.all(np.asarray(alpha) <= np.asarray(hi) + 1e-6)
        # a segment's bounds are within its group's, and narrower where K > 2
        g = np.asarray(group_ids(values, tf.edges))
        glo, ghi = (np.concatenate([[0.0], np.asarray(x)]) for x in opacity_bounds(tf))
        lo, hi = (np.asarray(x) for x in sample_opacity_bounds(values, tf))
        assert np.all(lo >= glo[g] - 1e-6) and np.all(hi <= ghi[g] + 1e-6)
        segments = tf.control.shape[-1] - 1  # 3 (random) or 31 (gaussian)
        assert np.mean(hi - lo) < (0.25 if segments > 10 else 0.75) * np.mean(ghi[g] - glo[g])


@pytest.mark.parametrize("family", ["random", "gaussian"])
def test_the_error_bound_holds_for_every_ray_and_every_step(viewer, tfs, family):
    tf = tfs[family]
    cv = viewer.current
    exact = viewer.exact(tf).reshape(-1, 4)[cv.index]
    approx = viewer.render(tf).reshape(-1, 4)[cv.index]
    bound = P._bounds(cv.refine_inputs(), tf, approx)
    true = np.sum((exact.astype(np.float64) - approx) ** 2, axis=1)
    assert np.all(true <= bound + 1e-6)
    assert np.median(bound) < 4.0  # not the trivial bound (4: every channel off by 1)
    full = viewer.exact(tf)
    for step in viewer.refine(tf, estimator="bound"):
        if step.estimated_psnr is not None:
            assert step.estimated_psnr <= pj.psnr(full, step.image) + 1e-6


def test_error_bounds_by_hand():
    # a ray whose exact alpha lies in [0.2, 0.5], colours at most 0.8: its RGB in
    # [0, 0.4] per channel; the approximation (0.1, 0.4, 0, 0.3) is at most 0.3, 0.4,
    # 0.4 and 0.2 from the farthest corner of that box
    b = P.error_bounds(np.array([[0.1, 0.4, 0.0, 0.3]]), np.array([0.2]), np.array([0.5]),
                       np.array([[0.8, 0.2, 0.8], [0.1, 0.8, 0.5]]))
    assert b.tolist() == pytest.approx([0.3 ** 2 + 0.4 ** 2 + 0.4 ** 2 + 0.2 ** 2])
