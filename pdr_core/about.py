"""What the package is: its version, the name it is installed under, and the command that installs an extra."""

from __future__ import annotations

__version__ = "0.1.0"
# the distribution's name (pyproject.toml's [project] name, what pip installs); "pdr" on PyPI is another project
DISTRIBUTION = "pdr-iekf"


def install_hint(extra: str) -> str:
    """The command that installs an optional extra of the package, e.g. ``pip install 'pdr-iekf[report]'``."""
    return f"pip install '{DISTRIBUTION}[{extra}]'"
