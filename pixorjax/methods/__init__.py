"""Ray classifiers and baselines behind one interface, registered by name.

``get(name).prepare(view, k)`` makes any method ready to re-render a sampled view at a
ray budget; see :mod:`pixorjax.methods.base` for the interface and
:mod:`pixorjax.methods.builtin` for the entries.
"""

from pixorjax.methods import builtin  # noqa: I001, F401  (registers the entries)
from pixorjax.methods import learned  # noqa: F401  (after them: the learned rows)
from pixorjax.methods.base import (
    Classifier,
    Method,
    Prepared,
    View,
    check_names,
    get,
    names,
    register,
    view_keys,
)

__all__ = ["Classifier", "Method", "Prepared", "View", "check_names", "get", "names",
           "register", "view_keys"]
