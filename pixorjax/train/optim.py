"""Adam with one learning rate per network (paper Sec. 4.3: PixOrNet and OpNet train at
their own rates): one ``optax.partition`` of ``optax.inject_hyperparams`` Adam states, one
label per network (PixOrNet's "pixornet" and "opnet", the metric and SR nets' single
"all"). Each constant rate is a float32 number in the optimizer state, so that
reduce-on-plateau (:func:`pixorjax.train.loop.fit`) changes it with :func:`set_rates` and
no compilation; a schedule (the metric net's cosine decay) sets its rate itself.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import optax

SINGLE = "all"  # the label of a model trained at one learning rate


def submodule_labels(params):
    """str, the label of each leaf of ``params`` (an nnx.State): the name of the
    top-level submodule that holds it (PixOrOpNet: "pixornet" or "opnet")."""
    return jax.tree_util.tree_map_with_path(lambda path, _: path[0].key, params)


def adam(rates: Mapping[str, float | optax.Schedule], labels: Callable | None = None
         ) -> optax.GradientTransformation:
    """Adam with one learning rate per label: ``optax.partition`` of one Adam per label
    of ``rates``. A float rate is injected (``optax.inject_hyperparams(optax.adam)``: a
    number in the state, :func:`set_rates`); an optax schedule sets the rate itself
    (``optax.adam(schedule)``, nothing to set). ``labels(params)`` gives each leaf's
    label (default: every leaf ``SINGLE``, with ``rates`` of that one label)."""
    if labels is None:
        if set(rates) != {SINGLE}:
            raise ValueError(f"one learning rate, labelled {SINGLE!r}, without labels; got "
                             f"{sorted(rates)}")
        labels = functools.partial(jax.tree.map, lambda _: SINGLE)
    return optax.partition({k: optax.adam(v) if callable(v) else
                            optax.inject_hyperparams(optax.adam)(learning_rate=v)
                            for k, v in rates.items()}, labels)


def set_rates(opt_state, rates: Mapping[str, float]):
    """``opt_state`` of :func:`adam` with the learning rate of each label of ``rates``
    set (float32, as injected; ValueError for a label on a schedule); the others
    unchanged."""
    inner = dict(opt_state.inner_states)
    for label, rate in rates.items():
        masked = inner[label]
        if not hasattr(masked.inner_state, "hyperparams"):
            raise ValueError(f"the learning rate of {label!r} follows a schedule")
        hp = dict(masked.inner_state.hyperparams)
        hp["learning_rate"] = jnp.asarray(rate, jnp.asarray(hp["learning_rate"]).dtype)
        inner[label] = masked._replace(inner_state=masked.inner_state._replace(hyperparams=hp))
    return opt_state._replace(inner_states=inner)


def get_rates(opt_state) -> dict[str, float]:
    """float, the learning rate of each label in ``opt_state`` of :func:`adam` (of those
    not on a schedule)."""
    return {k: float(v.inner_state.hyperparams["learning_rate"])
            for k, v in opt_state.inner_states.items() if hasattr(v.inner_state, "hyperparams")}
