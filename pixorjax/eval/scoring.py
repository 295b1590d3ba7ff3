"""Algorithm 1 against its baselines on one view (paper Sec. 4.4, 5.2; Tables 4-5).

:func:`evaluate_view` samples a view once, makes every registered method of
``cfg.methods`` ready at the same ray budget (:mod:`pixorjax.methods`: one interface,
no per-method branches), re-renders under many random TFs and scores each image against
the exact DVR image (PSNR, SSIM on premultiplied RGBA), timing every re-render side by
side (round-robin: one call of each method and of the exact references in turn, so that
load on the machine hits all of them alike). The JSON-ready result holds ``rays`` (total,
background, rendered, ratio), ``methods`` (per-TF ``psnr`` / ``ssim`` lists) and
``timing_s`` (median seconds per re-render).
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import numpy as np

from pixorjax import methods as classifiers
from pixorjax.cluster import clustering
from pixorjax.cluster.algorithm1 import MemberSettings
from pixorjax.cluster.clustering import KMeansSettings
from pixorjax.core import limits
from pixorjax.core.image import psnr, ssim
from pixorjax.core.tf import Palette
from pixorjax.core.tf_families import TF_FAMILIES, family_tf
from pixorjax.eval.timing import time_round_robin
from pixorjax.methods.settings import ClusterSettings
from pixorjax.renderer.exact import cached_fn, make_render_fn
from pixorjax.renderer.network import refine_factor
from pixorjax.renderer.samples import make_recomposite_fn, make_sample_fn, sample_view
from pixorjax.renderer.skipping import SpaceGrids

# The default set: the paper's rows (PixOrNet, SLIC) and the baselines at the same budget
# (low-res, histogram, probe-TF features, OpNet); ``classifiers.names()`` lists all,
# the learned metric embedding and the oracle ceiling among them.
METHODS = ("pixornet", "pixornet_views", "slic", "lowres", "histogram", "probe", "opnet")


# Algorithm 1's rendering settings: they change how a clustering re-renders, not the
# clustering, so that ``variants`` of them are scored on the same clusterings.
RENDER_FIELDS = tuple(f.name for f in dataclasses.fields(MemberSettings))
# the view of an evaluation: 512 x 512 (the paper's) and scikit-learn's KMeans (Sec. 4.4)
EVAL_CLUSTER = ClusterSettings.of(size=512, kmeans=KMeansSettings("kmeans"))


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """One view, many TFs, every method at the same ray budget.

    Attributes:
      cluster: how the view is clustered and re-rendered (its ``ratio`` gives the main
        report, its ``alpha_max`` bounds the TFs' opacities, its ``seed`` fixes them).
      tfs: random TFs scored (each method gets the same TFs); every TF set keeps its
        exact images, so that ``limits.check_tfs`` bounds them by memory.
      repeats: timing repeats (median).
      methods: which registered methods to run (``pixorjax.methods.base.names()``).
      spread: the random TFs' within-group opacity spread (:func:`random_tf`; 1 = the
        full range, 0 = constant opacity inside each group).
      family: the TF family of the main report (``pixorjax.core.tf_families.TF_FAMILIES``: "random",
        or "gaussian", narrow opacity peaks).
      ratios: further ray budgets swept with the same TFs (Fig. 4, speed against
        accuracy; the reference methods are left out).
      spreads: within-group opacity spreads of further random TF sets, scored on the main
        ratio's clusterings (the stability study).
      families: further TF families scored the same way.
      variants: further settings of Algorithm 1's rendering (dicts of
        :data:`RENDER_FIELDS`), scored and timed on the same clusterings.
    """

    cluster: ClusterSettings = EVAL_CLUSTER
    tfs: int = 20
    repeats: int = 5
    methods: tuple[str, ...] = METHODS
    spread: float = 1.0
    family: str = "random"
    ratios: tuple[float, ...] = ()
    spreads: tuple[float, ...] = ()
    families: tuple[str, ...] = ()
    variants: tuple[dict, ...] = ()

    def __post_init__(self):
        if not isinstance(self.cluster, ClusterSettings):
            raise ValueError(f"cluster must be a ClusterSettings, got "
                             f"{type(self.cluster).__name__}")
        if not isinstance(self.repeats, int) or self.repeats < 1:
            raise ValueError(f"repeats must be an integer >= 1, got {self.repeats!r}")
        object.__setattr__(self, "methods", classifiers.check_names(self.methods))
        for name in ("ratios", "spreads", "families"):
            _check_distinct(name, getattr(self, name))
        # every TF set (the main one, each spread and family) keeps its TFs' exact images
        limits.check_tfs(self.tfs, self.cluster.size ** 2, "tfs",
                         sets=1 + len(self.spreads) + len(self.families))
        self.cluster.features.check_fit_views(1, least=True)  # the method: at its n
        if not 0 <= self.spread <= 1:
            raise ValueError(f"spread must be in [0, 1], got {self.spread}")
        if not all(0 <= sp <= 1 for sp in self.spreads):
            raise ValueError(f"spreads must be in [0, 1], got {list(self.spreads)}")
        for r in self.ratios:
            if not 0 < r <= 1:
                raise ValueError(f"ratios must be in (0, 1], got {r}")
        for fam in (self.family, *self.families):
            if fam not in TF_FAMILIES:
                raise ValueError(f"unknown TF family {fam!r}; known: {', '.join(TF_FAMILIES)}")
        for v in self.variants:
            bad = sorted(set(v) - set(RENDER_FIELDS))
            if bad:
                raise ValueError(f"variants may set {', '.join(RENDER_FIELDS)}, not {bad}")
            self.cluster.updated(**v)  # validates the values
        for name in ("ratios", "spreads", "families", "variants"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

    @classmethod
    def of(cls, **flat) -> EvalConfig:
        """An evaluation from flat names: this class's fields and those of
        :meth:`ClusterSettings.of <pixorjax.methods.settings.ClusterSettings.of>` (over
        :data:`EVAL_CLUSTER`)."""
        own = {f.name for f in dataclasses.fields(cls)} - {"cluster"}
        args = {k: flat.pop(k) for k in list(flat) if k in own}
        return cls(cluster=EVAL_CLUSTER.updated(**flat), **args)

    def updated(self, **flat) -> EvalConfig:
        """This evaluation with some settings changed, by the flat names of :meth:`of`."""
        own = {f.name for f in dataclasses.fields(self)} - {"cluster"}
        args = {k: flat.pop(k) for k in list(flat) if k in own}
        return dataclasses.replace(self, cluster=self.cluster.updated(**flat), **args)

    def record(self) -> dict:
        """The flat names and values of :meth:`of`, JSON-ready (a report's ``config``)."""
        return _record(self.cluster, {f.name: getattr(self, f.name)
                                      for f in dataclasses.fields(self) if f.name != "cluster"})

    @classmethod
    def default_record(cls) -> dict:
        """The :meth:`record` of ``EvalConfig()``, without building one (the command
        line's defaults: its checks run on what is asked for, not on the defaults)."""
        return _record(EVAL_CLUSTER, {f.name: f.default for f in dataclasses.fields(cls)
                                      if f.name != "cluster"})


def _record(cluster: ClusterSettings, own: dict) -> dict:
    out = cluster.record()
    for name, v in own.items():
        out[name] = [dict(x) for x in v] if name == "variants" else (
            list(v) if isinstance(v, tuple) else v)
    return out


def _check_distinct(name: str, values) -> None:
    """ValueError naming ``name`` when ``values`` holds an entry twice (scored twice)."""
    values = list(values)
    twice = sorted({str(v) for i, v in enumerate(values) if v in values[:i]})
    if twice:
        raise ValueError(f"{name}: {', '.join(twice)} given more than once")


def _scores(ref, img) -> tuple[float, float]:
    return psnr(ref, img), ssim(ref, img)


def _models(model) -> dict:
    """The trained models by kind: a PixOrOpNet is the "pixornet" model; a dict is taken
    as it is (``{"pixornet": ..., "metric": ...}``)."""
    if model is None:
        return {}
    return dict(model) if isinstance(model, dict) else {"pixornet": model}


def _sample_view(volume, palette: Palette, cfg: EvalConfig, models: dict, say):
    """The view of ``cfg`` sampled once, as a :class:`classifiers.View`, and the TFs' key."""
    cs = cfg.cluster
    rcfg, cam = cs.render_config(), cs.camera()
    grids = SpaceGrids(rcfg)  # the volume's empty-space grids, for every render of the view
    occ = grids(volume, palette.edges[0])
    jax.block_until_ready(cached_fn(make_sample_fn, rcfg)(volume, cam, palette.edges, occ))
    t0 = time.perf_counter()  # (compiled above: the pass alone is timed)
    _, fg = sample_view(volume, cam, palette.edges, rcfg, align=cs.align, occ=occ,
                        label=str(cs.view))
    sample_s = time.perf_counter() - t0
    k_tfs, keys = classifiers.view_keys(cs.seed)
    view = classifiers.View(volume=volume, palette=palette, camera=cam, fg=fg,
                         render_config=rcfg, settings=cs, models=models, keys=keys, log=say,
                         setup_s={"sample": sample_s}, grids=grids)
    return view, k_tfs


def user_costs(setup_s: dict, used: dict, timing: dict) -> dict:
    """What a camera move costs each timed method: ``setup_total_s`` (the
    view's sampling pass plus every per-view step the method used: features, fits,
    clustering, packing, in ``setup_s``), ``first_image_s`` (that plus one re-render)
    and ``break_even_tfs`` (TF changes on one view before the method beats rendering
    each exactly: setup / (DVR - re-render); None if it never does), each {NAME: value}."""
    out = {"setup_total_s": {}, "first_image_s": {}, "break_even_tfs": {}}
    for name, keys in used.items():
        if timing.get(name) is None or "dvr" not in timing:
            continue
        setup = setup_s.get("sample", 0.0) + sum(setup_s.get(k, 0.0) for k in set(keys))
        gain = timing["dvr"] - timing[name]
        out["setup_total_s"][name] = setup
        out["first_image_s"][name] = setup + timing[name]
        out["break_even_tfs"][name] = setup / gain if gain > 0 else None
    return out


def error_text(exc: BaseException) -> str:
    """One line for a failure in a report: ``"Type: message"`` (its first line)."""
    if isinstance(exc, _Repeated):
        return str(exc)
    first = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {first[0]}" if first else type(exc).__name__


class _Scoring:
    """The methods of one evaluation, prepared once per budget, scored on TF sets.

    A method that raises (an ``Exception``, not Ctrl-C) while it is prepared, renders or
    is scored is left out of that entry and recorded in the entry's ``errors`` and in
    :attr:`errors` (its first failure); the other methods go on. A failed preparation
    is kept, so the entries that reuse it record the same error without retrying it.
    """

    def __init__(self, view, methods, cfg: EvalConfig, k_tfs):
        self.view, self.methods, self.cfg, self.k_tfs = view, methods, cfg, k_tfs
        self.prepared, self.once_timed = {}, {}  # (name, k, render) -> Prepared; every_ray
        self.used = {}  # (name, k, render) -> the View.once names its preparation used
        self.tf_sets = {}
        self.errors = {}  # method name -> "Type: message", its first failure
        self.exact = cached_fn(make_render_fn, view.render_config)
        self.recomposite = cached_fn(make_recomposite_fn, view.render_config)

    def tf_set(self, family: str, spread: float):
        """(TFs, exact images) of a family; the same keys for every set (paired)."""
        if (family, spread) not in self.tf_sets:
            cfg, v = self.cfg, self.view
            tfs = [family_tf(family, kk, v.palette, alpha_max=cfg.cluster.alpha_max,
                             spread=spread)
                   for kk in jax.random.split(self.k_tfs, cfg.tfs)]
            refs = [np.asarray(self.exact(v.volume, v.camera, tf, v.occ(tf.edges)))
                    for tf in tfs]
            self.tf_sets[(family, spread)] = (tfs, refs)
        return self.tf_sets[(family, spread)]

    def use(self, render: dict) -> None:
        """Score with these rendering settings (RENDER_FIELDS) from now on."""
        self.cfg = dataclasses.replace(self.cfg, cluster=self.cfg.cluster.updated(**render))
        self.view.settings = self.cfg.cluster

    def prepare(self, method, k):
        """``method.prepare(view, k)``, once per budget and rendering settings; a failure
        is kept and raised again (as a ``RuntimeError`` with the first one's text)."""
        key = (method.name, k, self.cfg.cluster.members)
        if key not in self.prepared:
            self.view.trace = []  # the per-view steps this preparation uses (user_costs)
            try:
                self.prepared[key] = method.prepare(self.view, k)
            except Exception as exc:
                self.prepared[key] = error_text(exc)
                raise
            finally:
                self.used[key], self.view.trace = self.view.trace, None
        p = self.prepared[key]
        if isinstance(p, str):
            raise _Repeated(p)
        return p

    def _one(self, method, k, tfs, refs, timed: bool):
        """One method's (scores entry, images, timing calls) at budget k; raises on failure."""
        p = self.prepare(method, k)
        imgs = [p.image(tf) for tf in tfs]
        calls = {}
        if timed and not (method.every_ray and method.name in self.once_timed):
            calls = p.calls(tfs[0])
            for fn, args in calls.values():  # fails here, not in the timing rounds
                jax.block_until_ready(fn(*args))
        s = [_scores(r, i) for r, i in zip(refs, imgs, strict=True)]
        entry = {"psnr": [a for a, _ in s], "ssim": [b for _, b in s],
                 "rays_cast": int(p.rays_cast), **({"info": p.info} if p.info else {})}
        return entry, imgs, calls

    def score(self, ratio, tf_set, *, timed=True, keep=False, worst=False,
              references=True, progress=None) -> dict:
        """Every method (without the references whose every image costs a clustering,
        the oracle, unless ``references``) at one budget on one TF set: the report entry
        of that budget. ``progress(entry)``, if given, gets the entry so far (``rays``,
        ``methods``, ``errors``) after each method."""
        v, (tfs, refs) = self.view, tf_set
        k = clustering.num_clusters_for(v.num_fg, ratio)
        v.say(f"  ratio {100 * ratio:g}%: {k} rays ray-cast")
        methods, kept, worst_images, errors = {}, {}, {}, {}
        out = {"rays": {"total": v.height * v.width, "background": v.height * v.width - v.num_fg,
                        "rendered": k, "ratio": ratio}, "methods": methods, "errors": errors}
        calls = {"dvr": (self.exact, (v.volume, v.camera, tfs[0], v.occ(tfs[0].edges))),
                 "recomposite": (self.recomposite, (v.fg, tfs[0]))}
        for method in self.methods:
            if method.per_tf_cost and not references:
                continue
            try:
                entry, imgs, more = self._one(method, k, tfs, refs, timed)
            except Exception as exc:
                errors[method.name] = error_text(exc)
                self.errors.setdefault(method.name, errors[method.name])
                v.say(f"    {method.name:15s} FAILED: {errors[method.name]}")
                if progress is not None:
                    progress(out)
                continue
            methods[method.name] = entry
            calls.update(more)
            if keep:
                kept[method.name] = np.asarray(imgs[0], np.float32)
            if worst:
                i = int(np.argmin(entry["psnr"]))
                worst_images[method.name] = {"tf": i, "exact": refs[i].astype(np.float32),
                                             "image": np.asarray(imgs[i], np.float32)}
            v.say(f"    {method.name:15s} PSNR median {np.median(entry['psnr']):6.2f} dB")
            if progress is not None:
                progress(out)
        if timed:
            out["timing_s"] = self._time(calls)
            render = self.cfg.cluster.members
            out.update(user_costs(v.setup_s, {n: self.used.get((n, k, render), [])
                                              for n in methods}, out["timing_s"]))
        if keep:
            out["images"] = {"exact": refs[0].astype(np.float32), **kept}
        if worst:
            out["worst_images"] = worst_images
        return out

    def _time(self, calls) -> dict:
        """Round-robin times; a budget-free method is timed at its first budget only."""
        timing = time_round_robin(calls, repeats=self.cfg.repeats)
        for method in self.methods:
            if method.every_ray and (method.name in timing or method.name in self.once_timed):
                self.once_timed.setdefault(method.name, timing.get(method.name))
                timing[method.name] = self.once_timed[method.name]
        self.view.say("    re-render (median of round-robin calls): " + ", ".join(
            f"{n} {1e3 * t:.2f} ms" for n, t in timing.items() if t is not None))
        return timing


class _Repeated(RuntimeError):
    """A preparation that failed before, raised again with its first text."""


def evaluate_view(model, volume, palette: Palette, cfg: EvalConfig | None = None, *,
                  keep_images: bool = False, keep_worst: bool = False, log=None,
                  on_result=None) -> dict:
    """Score and time every method of ``cfg.methods`` on one view (see module docstring).

    Args:
      model: a trained PixOrOpNet (the "pixornet" model), or a dict of trained models by
        kind (``{"pixornet": ..., "metric": ...}``), or None; each method says which
        kinds it needs (:attr:`pixorjax.methods.base.Method.needs`).
      volume, palette: the scene and its colour groups (the model's).
      cfg: the evaluation settings (default ``EvalConfig()``): ``cluster.ratio`` gives
        the main report; ``cfg.ratios`` add entries to ``sweep`` (the same TFs, exact images and
        features; reference methods, the oracle, left out), ``cfg.spreads`` to
        ``spreads`` (``spread``, ``rays``, ``methods``, no timing: the main ratio's
        clusterings under TFs drawn from the same keys with that spread),
        ``cfg.families`` to ``families`` (``family``, ``rays``, ``methods``) and
        ``cfg.variants`` (Algorithm 1's rendering settings) to ``variants``
        (``settings``, ``rays``, ``methods``, ``timing_s``, ``families``; the oracle
        left out), all at the main ratio unless said otherwise.
      keep_images: also return ``images``: float32 RGBA [H, W, 4] of the first TF at the
        main ratio, ``exact`` and one per method (not JSON; pop it before writing).
      keep_worst: also return ``worst_images`` in the main report and in each family's
        entry: per method its worst TF's index, exact image and re-render (not JSON).
      log: optional ``log(str)`` for progress lines.
      on_result: optional ``on_result(partial)``, called after each method of each entry
        with the report so far: a JSON-ready copy (no images) with ``"partial": True``
        and the entry in progress in its place (the main entry's keys, or the last item
        of ``sweep``, ``spreads`` or ``families``; ``variants`` after each variant).
        Write it to keep what was measured when a long run dies.

    Returns:
      dict with ``rays``, ``methods`` (NAME: ``psnr``, ``ssim`` lists over the TFs,
      ``rays_cast`` and, where the method gives one, ``info``: e.g. SLIC's superpixels and
      splits, :meth:`pixorjax.methods.base.Classifier.clustering_info`), ``errors``
      (NAME: ``"Type: message"``, each method that raised, its first failure: such a
      method is missing from the entries where it failed,
      each of which lists it in its own ``errors``, and the others are scored as
      usual), ``timing_s`` (median re-render seconds per timed method, plus ``dvr``,
      ``recomposite`` and ``pixornet_alpha_update``), ``setup_s`` (features, fits and
      clusterings, once per view), ``sweep`` (one such dict per ratio), ``spreads``,
      ``families`` and ``config``.
    """
    say, cfg = log or (lambda s: None), EvalConfig() if cfg is None else cfg
    models = _models(model)
    methods = _checked_methods(cfg, models, volume, palette)
    view, k_tfs = _sample_view(volume, palette, cfg, models, say)
    run = _Scoring(view, methods, cfg, k_tfs)
    ratio = cfg.cluster.ratio
    say(f"view {cfg.cluster.view}: {view.num_fg} foreground rays of "
        f"{view.height * view.width}, {cfg.tfs} {cfg.family} TFs")
    main = {}
    publish = _publisher(main, run, cfg, on_result)
    main_set = run.tf_set(cfg.family, cfg.spread)
    main.update(run.score(ratio, main_set, keep=keep_images, worst=keep_worst,
                          progress=publish(None)))
    main["sweep"], main["spreads"], main["families"], main["variants"] = [], [], [], []
    for r in cfg.ratios:
        main["sweep"].append(run.score(r, main_set, references=False,
                                       progress=publish("sweep")))
    for spread in cfg.spreads:  # the same clusterings under TFs of another spread
        say(f"  TFs with within-group opacity spread {spread:g}")
        main["spreads"].append({"spread": spread, **run.score(
            ratio, run.tf_set("random", spread), timed=False,
            progress=publish("spreads", spread=spread))})
    for fam in cfg.families:
        say(f"  TF family {fam}")
        main["families"].append({"family": fam, **run.score(
            ratio, run.tf_set(fam, 1.0), timed=False, worst=keep_worst,
            progress=publish("families", family=fam))})
    for v in cfg.variants:
        main["variants"].append(_variant(run, dict(v), main_set, cfg.families))
        publish("variants")(None)
    run.use(dataclasses.asdict(cfg.cluster.members))
    main["setup_s"] = view.setup_s
    main["config"] = cfg.record()
    main["model"] = _model_info(models, palette)
    if not main["model"]:
        del main["model"]
    main["errors"] = dict(run.errors)
    return main


def _checked_methods(cfg: EvalConfig, models: dict, volume, palette: Palette) -> list:
    """The methods of ``cfg``; ValueError naming those that need a missing model, or
    what a method cannot do on ``volume`` (:meth:`~pixorjax.methods.base.Method.check`),
    before any work."""
    methods = [classifiers.get(name) for name in cfg.methods]
    missing = sorted({m.name for m in methods for kind in m.needs if models.get(kind) is None})
    if missing:
        raise ValueError(f"methods {missing} need a trained model")
    for m in methods:
        m.check(volume, palette, cfg.cluster)
    return methods


_NOT_JSON = ("images", "worst_images")


def _json_part(entry: dict) -> dict:
    """``entry`` without its images, and its ``families`` items without theirs."""
    out = {k: v for k, v in entry.items() if k not in _NOT_JSON}
    if "families" in out:
        out["families"] = [_json_part(e) for e in out["families"]]
    return out


def _publisher(main: dict, run: _Scoring, cfg: EvalConfig, on_result):
    """``publish(key, **extra)``: a ``progress(entry)`` callback for :meth:`_Scoring.score`
    that calls ``on_result`` with the report so far: ``entry`` in progress as the main
    entry (``key`` None) or as the last item of ``main[key]`` (after the ``extra`` keys);
    ``progress(None)`` publishes ``main`` as it is."""

    def publish(key, **extra):
        def progress(entry):
            if on_result is None:
                return
            rep = _json_part(main)
            if key is None and entry is not None:
                rep.update(_json_part(entry))
            elif key is not None and entry is not None:
                rep[key] = [*rep.get(key, []), _json_part({**extra, **entry})]
            rep.update(setup_s=dict(run.view.setup_s), config=cfg.record(),
                       errors=dict(run.errors), partial=True)
            on_result(json.loads(json.dumps(rep)))  # a copy that later results leave alone

        return progress

    return publish


def _variant(run: _Scoring, render: dict, main_set, families) -> dict:
    """One entry of ``variants``: the same clusterings rendered with ``render``."""
    run.use(render)
    run.view.say(f"  rendering variant {render}")
    ratio = run.cfg.cluster.ratio
    out = {"settings": render, **run.score(ratio, main_set, references=False)}
    out["families"] = [{"family": f, **run.score(ratio, run.tf_set(f, 1.0),
                                                 timed=False, references=False)}
                       for f in families]
    return out


def _model_info(models: dict, palette: Palette) -> dict:
    """What the report says of the PixOrNet model (empty without one)."""
    model = models.get("pixornet")
    if model is None:
        return {}
    return {"groups": model.cfg.groups, "samples": model.cfg.samples,
            "refine": refine_factor(model, palette.num_groups),
            "widths": list(model.cfg.widths)}


# the reports of evaluate_view (Tables 4-5, Fig. 4), kept in their own module
