"""Progressive re-rendering (pixorjax.apps.progressive, pixorjax.apps.estimators and
pixorjax.cluster.error): the cluster image first, then clipped to every ray's bounds, rays
made exact in the estimator's order, the exact image at the end; budgets, estimates and
bounds."""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.apps import estimators as E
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


@pytest.mark.parametrize("estimator", sorted(E.ESTIMATORS))
@pytest.mark.parametrize("family", ["random", "gaussian"])
def test_full_refinement_is_the_exact_image(viewer, tfs, estimator, family):
    tf = tfs[family]
    exact = viewer.exact(tf)
    steps = list(viewer.refine(tf, estimator=estimator))
    first = viewer.render(tf)
    np.testing.assert_array_equal(steps[0].image, first)  # the cluster image, as rendered
    assert all(s.image is steps[1].image for s in steps[1:])  # then one buffer, in place
    last = steps[-1]
    assert last.done and last.rays_refined + last.rays_bounded == last.rays
    assert last.estimated_psnr == np.inf
    np.testing.assert_allclose(last.image, exact, atol=1e-5)
    assert np.abs(first - exact).max() > 1e-3  # the cluster image was not exact already
    counts = [s.rays_refined for s in steps]
    # then the representatives, which the cluster render composited (none is bounded
    # without bounds), with the bounds if the estimator has them
    k = viewer.current.num_clusters
    bounded = E.get_estimator(estimator).needs_bound
    assert counts[0] == 0 and steps[0].rays_bounded == 0
    assert counts[1] == k if not bounded else 0 < counts[1] <= k
    assert all(a < b for a, b in itertools.pairwise(counts[1:]))
    batches = np.diff(counts[1:])  # after the first batch, each GROWTH times the last
    assert all(b == P.GROWTH * a for a, b in itertools.pairwise(batches[:-1]))
    assert len(steps) <= 4 + int(np.log(last.rays) / np.log(P.GROWTH))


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
    # with bounds: a ray is exact, or its value lies in its box (clipped), never farther
    # from the exact value than in the cluster image, channel by channel
    for step in viewer.refine(tf, estimator="spread"):
        img = step.image.reshape(-1, 4)[pixels]
        assert np.all(np.abs(img - exact[pixels]) <= np.abs(first[pixels] - exact[pixels])
                      + 1e-6)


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
        E.CheckRays(prior=-1.0)
    with pytest.raises(TypeError, match="budget must be a pixorjax Budget"):
        viewer.refine(tfs["random"], {"rays": 3})
    other = pj.random_tf(jax.random.key(0), pj.default_palette(viewer.volume, 3))
    with pytest.raises(ValueError, match="tf has 3 colour groups"):
        viewer.refine(other)
    with pytest.raises(ValueError, match="need a budget"):
        viewer.render(tfs["random"], estimator="check")


# --------------------------------------------------------------------------- estimators

def _state(labels, error, refined, **kw):
    labels = np.asarray(labels)
    f = labels.size
    return E.RefineState(labels=labels, num_clusters=int(labels.max()) + 1, num_pixels=100,
                         values=np.zeros((f, 4), np.float32), refined=np.asarray(refined, bool),
                         bounded=np.zeros(f, bool), error=np.asarray(error, float), **kw)


def test_a_cluster_of_identical_members_has_no_estimated_error():
    # cluster 0: members identical to their representative (error 0 when checked);
    # cluster 1: two distinct members (the checked one is wrong by 0.5)
    state = _state([0, 0, 0, 1, 1], [0, 0, 0, 0.5, 0], [1, 0, 0, 1, 0])
    est = E.CheckRays(prior=0.0)
    assert est.per_ray(state).tolist() == [0.0, 0.5]
    assert est.remaining(state) == pytest.approx(0.5)  # one unrefined ray of cluster 1
    assert est.estimate(state).tolist() == [0.0, 0.0, 0.0, 0.0, 0.5]
    order = est.order(state, np.random.default_rng(0))
    assert order[0] == 4 and sorted(order[1:]) == [1, 2]  # the wrong cluster first
    assert E.RandomOrder().remaining(state) == pytest.approx(0.25 * 3)
    # the default shrinks each cluster's mean toward the mean of all refined rays (0.25)
    # by one ray's weight: (0 + 0.25) / 2 and (0.5 + 0.25) / 2
    shrunk = E.CheckRays()
    assert shrunk.per_ray(state).tolist() == pytest.approx([0.125, 0.375])
    assert shrunk.remaining(state) == pytest.approx(2 * 0.125 + 0.375)
    assert shrunk.order(state, np.random.default_rng(0))[0] == 4
    # a cluster found right again and again tends to 0
    state = _state([0] * 9 + [1], [0] * 9 + [0.5], [1] * 8 + [0, 1])
    assert shrunk.per_ray(state)[0] == pytest.approx((0.5 / 9) / 9)


class _Interp:
    """RefineInputs' fields that NeighbourSpread reads."""

    def __init__(self, reps, neighbours, weights):
        self.representatives = np.asarray(reps)
        self.neighbours = np.asarray(neighbours, np.int32)
        self.weights = np.asarray(weights, np.float32)
        self.clusters_padded = 0
        self.render_config = pj.RenderConfig()


def test_members_whose_representatives_agree_have_no_estimated_spread():
    # rays 0 and 3 are the representatives of clusters 0 and 1; ray 1 sits between two
    # representatives of one colour, ray 2 between two of different colours, ray 4
    # copies its representative and has a wrong alpha bound
    reps = [0, 3]
    inputs = _Interp(reps, [[0, 0], [0, 0], [0, 1], [1, 1], [1, 1]],
                     [[1, 0], [0.5, 0.5], [0.5, 0.5], [1, 0], [1, 0]])
    state = _state([0, 0, 1, 1, 1], np.zeros(5), [1, 0, 0, 1, 0], inputs=inputs,
                   bound=np.array([0, 9, 9, 0, 0.01]), alpha_width=np.array([0, 0, 0, 0, 0.2]))
    state.values[[0, 1]] = [0.2, 0.2, 0.2, 0.5]
    state.values[[3, 4]] = [0.6, 0.2, 0.2, 0.5]
    state.values[2] = [0.4, 0.2, 0.2, 0.5]  # the mean of its two representatives
    est = E.NeighbourSpread()
    assert est.first(state, None).tolist() == []  # both representatives are exact
    s = est.scores(state)
    # ray 2: half of (0.2)^2 from each; ray 4: 0.2^2 from its alpha, capped at its bound
    assert s[[1, 2, 4]].tolist() == pytest.approx([0.0, 0.04, 0.01])
    assert est.order(state, None).tolist() == [2, 4, 1]
    assert est.remaining(state) == pytest.approx(0.05)
    # once ray 2 is refined and found off by 0.08 (twice its estimate), the others'
    # estimates double, still capped at their bounds
    state.record(np.array([2]), np.array([[0.4, 0.2, 0.2 + 0.08 ** 0.5, 0.5]], np.float32))
    assert est.estimate(state)[[1, 4]].tolist() == pytest.approx([0.0, 0.01])
    assert est.remaining(state) == pytest.approx(0.01)


def test_check_rays_draw_the_asked_number_of_members_of_every_cluster():
    labels = np.repeat(np.arange(5), [1, 2, 3, 10, 4])
    state = _state(labels, np.zeros(labels.size), np.zeros(labels.size))
    rng = np.random.default_rng(0)
    for checks in (1, 2, 3):
        rows = E.CheckRays(checks).first(state, rng)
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
                         estimator=E.CheckRays(prior=0.0), steps=cv.labels.size):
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

def test_bin_opacity_bounds_bracket_every_sample(tfs):
    from pixorjax.core.tf import bin_opacity_bounds, classify, opacity_bounds, refined_ids

    values = jax.random.uniform(jax.random.key(5), (20000,), minval=0.0, maxval=1.1)
    for tf in tfs.values():
        for bins in (1, 8):
            for step in (1.0, 0.5):
                @jax.jit
                def both(values, tf, bins=bins, step=step):
                    return (bin_opacity_bounds(tf, bins, step), classify(values, tf, step)[1],
                            refined_ids(values, tf.edges, bins))

                (lo, hi), alpha, b = both(values, tf)
                lo, hi = (np.concatenate([[0.0], np.asarray(x)]) for x in (lo, hi))
                alpha, b = np.asarray(alpha), np.asarray(b)
                assert np.all(lo[b] <= alpha + 1e-6) and np.all(alpha <= hi[b] + 1e-6)
                # every bound is reached (to the sampling): not a loose one
                top = np.full(hi.size, -1.0)
                np.maximum.at(top, b, alpha)
                seen = np.unique(b[b > 0])
                assert np.all(top[seen] > hi[seen] - 0.05)
        # one bin per group: the group's bounds; eight: narrower
        glo, ghi = (np.asarray(x) for x in opacity_bounds(tf))
        lo, hi = (np.asarray(x) for x in bin_opacity_bounds(tf, 1))
        np.testing.assert_allclose(lo, glo, atol=1e-6)
        np.testing.assert_allclose(hi, ghi, atol=1e-6)
        lo8, hi8 = (np.asarray(x).reshape(-1, 8) for x in bin_opacity_bounds(tf, 8))
        assert np.mean(hi8 - lo8) < 0.75 * np.mean(ghi - glo)


def test_a_ray_box_by_hand():
    from pixorjax.cluster.error import farthest, ray_box

    # two groups of one bin each; group 1 has opacity 0.5 and colour (0.2, 0.4, 0.6),
    # group 2 opacity in [0, 0.25] and colour (1, 0, 0)
    tf = pj.TransferFunction(edges=np.array([0.0, 0.5, 1.0], np.float32),
                             colors=np.array([[0.2, 0.4, 0.6], [1, 0, 0]], np.float32),
                             alpha_range=np.array([[0.5, 0.5], [0.0, 0.25]], np.float32),
                             control=np.array([[0, 1], [0, 1]], np.float32))
    counts = np.array([[3, 0], [0, 2], [1, 1], [0, 0]], np.float32)
    lo, hi = (np.asarray(x) for x in ray_box(counts, tf))
    a = 1 - 0.5 ** 3  # three samples of opacity 0.5: alpha and colour known exactly
    np.testing.assert_allclose(lo[0], [0.2 * a, 0.4 * a, 0.6 * a, a], rtol=1e-6)
    np.testing.assert_allclose(hi[0], lo[0], rtol=1e-6)
    b = 1 - 0.75 ** 2  # two samples of opacity in [0, 0.25]
    np.testing.assert_allclose(lo[1], [0, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(hi[1], [b, 0, 0, b], rtol=1e-6)
    c_lo, c_hi = 0.5, 1 - 0.5 * 0.75  # one of each: colours of both groups possible
    np.testing.assert_allclose(lo[2], [0.2 * c_lo, 0, 0, c_lo], rtol=1e-6)
    np.testing.assert_allclose(hi[2], [c_hi, 0.4 * c_hi, 0.6 * c_hi, c_hi], rtol=1e-6)
    np.testing.assert_array_equal(hi[3], 0)  # no sample: exactly transparent
    # early stop: the ray may end before its last samples, so alpha may be lower
    lo_e, _ = (np.asarray(x) for x in ray_box(counts, tf, early_stop=0.01))
    np.testing.assert_array_equal(lo_e, 0)
    # the farthest corner of [0, 1]^4 from 0.25 everywhere is 0.75 away per channel
    d = farthest(np.full((1, 4), 0.25), np.zeros((1, 4)), np.ones((1, 4)))
    assert float(d[0]) == pytest.approx(4 * 0.75 ** 2)


@pytest.mark.parametrize("family", ["random", "gaussian"])
def test_every_exact_ray_lies_in_its_box(viewer, tfs, family):
    from pixorjax.cluster.error import ray_box

    tf = tfs[family]
    cv = viewer.current
    exact = viewer.exact(tf).reshape(-1, 4)[cv.index]
    counts = np.asarray(cv.view.counts)
    lo, hi = (np.asarray(x) for x in ray_box(counts, tf))
    assert np.all(lo <= exact + 1e-6) and np.all(exact <= hi + 1e-6)
    approx = viewer.render(tf).reshape(-1, 4)[cv.index]
    width = np.sum((hi - lo) ** 2, axis=1)
    # not the trivial box (4: every channel in [0, 1]); far narrower for narrow peaks
    assert np.median(width) < (2.5 if family == "random" else 0.5)
    if family == "gaussian":  # narrow peaks: rays that see none are exactly transparent
        zero = np.all(hi == 0, axis=1)
        assert zero.mean() > 0.05 and np.all(exact[zero] < 1e-6)
        assert np.abs(approx[zero]).max() > 1e-3  # which the cluster image did not know


@pytest.mark.parametrize("family", ["random", "gaussian"])
def test_the_bound_estimate_is_a_lower_bound_at_every_step(viewer, tfs, family):
    tf = tfs[family]
    full = viewer.exact(tf)
    for name in ("bound", "spread"):
        run = P.Refinement(viewer.current.refine_inputs(), tf, viewer.render(tf), name)
        run.clip_to_bounds()
        true = np.sum((full.reshape(-1, 4)[viewer.current.index]
                       - run.state.values.astype(np.float64)) ** 2, axis=1)
        assert np.all(true <= run.state.bound + 1e-6)
        if name == "bound":
            for step in viewer.refine(tf, estimator="bound"):
                if step.estimated_psnr is not None and not step.done:  # done: exact
                    assert step.estimated_psnr <= pj.psnr(full, step.image) + 1e-6


def test_bounded_rays_are_exact_without_compositing(viewer, tfs):
    tf = tfs["gaussian"]
    exact = viewer.exact(tf).reshape(-1, 4)
    cv = viewer.current
    steps = viewer.refine(tf, estimator="bound")
    next(steps)
    clipped = next(steps)
    run = P.Refinement(cv.refine_inputs(), tf, viewer.render(tf), "bound")
    run.clip_to_bounds()
    rows = np.flatnonzero(run.state.bounded)
    assert rows.size == clipped.rays_bounded > 0
    # the representatives come with the clipped image, those bounded excepted
    assert clipped.rays_refined == np.sum(~run.state.bounded[cv.representatives])
    err = np.abs(clipped.image.reshape(-1, 4)[cv.index[rows]] - exact[cv.index[rows]])
    assert err.max() <= 1e-6
    last = list(steps)[-1]
    assert last.done and last.rays_refined == last.rays - clipped.rays_bounded


def test_the_spread_order_beats_random_on_a_view(viewer, tfs):
    """The ray count to 35 dB and the rank correlation with the true error, against
    random order, on the test scene (the benchmark measures the real volumes)."""
    from pixorjax.bench.progressive import first_batch_spearman

    tf = tfs["random"]
    exact = viewer.exact(tf)
    cluster = viewer.render(tf)
    rho = first_batch_spearman(viewer, tf, "spread", cluster, exact, seed=0)
    assert rho is not None and rho > 0.5
    assert first_batch_spearman(viewer, tf, "random", cluster, exact, seed=0) is None

    def mse_after(estimator, rays):
        step = viewer.render(tf, P.Budget(rays=rays), estimator=estimator, seed=0)
        return float(np.mean((step.image - exact) ** 2))

    k = viewer.current.num_clusters
    assert mse_after("spread", 3 * k) < 0.7 * mse_after("random", 3 * k)
