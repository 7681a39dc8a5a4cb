"""pdr_core: pedestrian dead reckoning from phone IMUs (NumPy; inference only, never imports torch).

``pdr_core.track(path)`` tracks one recording (:func:`pdr_core.pipeline.track.track`). The modules below import
from the package's own modules, never from this one (``pdr_core.about`` holds the version and the install hint).
"""

from pdr_core.about import DISTRIBUTION, __version__, install_hint
from pdr_core.errors import InputError

__all__ = ["DISTRIBUTION", "InputError", "__version__", "install_hint", "track"]


def track(path, model=None, config=None, init: str = "auto"):
    """Track one recording, a sequence file or any raw recording an importer recognises: its trajectory, summary
    and metrics (:func:`pdr_core.pipeline.track.track`, which says more)."""
    from pdr_core.pipeline.track import track as _track

    return _track(path, model=model, config=config, init=init)
