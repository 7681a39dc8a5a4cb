"""``pdr-train``: command-line entry point of training."""

from __future__ import annotations

import sys

import click


@click.command(name="pdr-train", context_settings={"help_option_names": ["-h", "--help"]})
def train_cmd() -> None:
    """Train the noise adapter (not available in this version)."""
    click.echo("pdr-train: error: training is not available in this version of pdr", err=True)
    sys.exit(2)
