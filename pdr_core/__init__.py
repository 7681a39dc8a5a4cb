"""pdr_core: pedestrian dead reckoning from phone IMUs (NumPy; inference only, never imports torch)."""

from pdr_core.errors import InputError

__version__ = "0.1.0"
__all__ = ["InputError", "__version__"]
