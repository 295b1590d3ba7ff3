"""Applications for people using the renderer: the interactive :class:`~.viewer.Viewer`,
clustered views and the TF explorer (:mod:`.clustered`), TF fitting (:mod:`.fit`)."""
