"""Applications for people using the renderer: the interactive viewer (:mod:`.viewer`)."""

from pixorjax.apps.viewer import Viewer

__all__ = ["Viewer"]
