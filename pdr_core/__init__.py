"""pdr_core: pedestrian dead reckoning from phone IMUs (NumPy; inference only, never imports torch)."""

from pdr_core.errors import InputError

__version__ = "0.1.0"
# the distribution's name (pyproject.toml's [project] name, what pip installs); "pdr" on PyPI is another project
DISTRIBUTION = "pdr-iekf"
__all__ = ["DISTRIBUTION", "InputError", "__version__", "install_hint"]


def install_hint(extra: str) -> str:
    """The command that installs an optional extra of the package, e.g. ``pip install 'pdr-iekf[report]'``."""
    return f"pip install '{DISTRIBUTION}[{extra}]'"
