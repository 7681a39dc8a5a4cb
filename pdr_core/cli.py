"""Command-line entry points (thin): parse, call one library function, write, report.

Bad input -> one line on stderr naming the file and the problem, exit code 2; an internal error -> one
line with a hint to report it, exit code 1 (``PDR_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import click

from pdr_core.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, InputError


def _fail(prog: str, msg: str, code: int) -> None:
    click.echo(f"{prog}: error: {msg}", err=True)
    sys.exit(code)


def guarded(prog: str):
    """Turn InputError into one line + exit 2, anything unexpected into one line + exit 1."""

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except InputError as e:
                _fail(prog, str(e), EXIT_BAD_INPUT)
            except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException, SystemExit):
                raise
            except KeyboardInterrupt:
                _fail(prog, "interrupted", 130)
            except MemoryError:
                _fail(prog, "out of memory (try fewer or shorter inputs at once)", EXIT_INTERNAL)
            except Exception as e:  # noqa: BLE001 - the last line of defence
                if os.environ.get("PDR_DEBUG"):
                    raise
                _fail(prog, f"internal error: {type(e).__name__}: {e} (please report it; PDR_DEBUG=1 shows the traceback)", EXIT_INTERNAL)

        return wrapper

    return deco


def progress_bar(items, desc: str):
    """A progress bar on stderr (hidden when stderr is not a terminal)."""
    from tqdm import tqdm

    items = list(items)
    return tqdm(items, desc=desc, unit="file", file=sys.stderr, disable=None if len(items) > 1 else True, leave=False)


# --- pdr-import ------------------------------------------------------------------------------------------


@click.command(name="pdr-import", context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("fmt", metavar="FORMAT", type=click.Choice(["inria", "oxiod", "ridi", "ronin"]))
@click.argument("src", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--rate", "rate_hz", type=float, default=200.0, show_default=True, help="Output IMU rate (Hz).")
@click.option("--force", is_flag=True, help="Overwrite existing output files.")
@click.option("--quiet", "-q", is_flag=True, help="Print only errors.")
@guarded("pdr-import")
def import_cmd(fmt: str, src: Path, out: Path, rate_hz: float, force: bool, quiet: bool) -> None:
    """Import raw recordings of FORMAT from SRC into the sequence format.

    SRC is one recording or a dataset root. OUT is a folder that receives one NAME.h5 per recording, or a
    file name ending in .h5 when SRC is one recording. Existing outputs are kept unless --force.
    """
    from pdr_core.importing import import_recordings

    summary = import_recordings(fmt, src, out, rate_hz=rate_hz, force=force, progress=lambda it: progress_bar(it, "importing"))
    if not quiet:
        for n in summary.notices:
            click.echo(f"notice: {n}", err=True)
        click.echo(summary.table())
    for r in summary.failed:
        click.echo(f"pdr-import: error: {r.error}", err=True)
    ok = len(summary.rows) - len(summary.failed)
    if not quiet:
        click.echo(f"\n{ok} of {len(summary.rows)} recording(s) imported into {out}", err=True)
    if summary.failed:
        sys.exit(EXIT_BAD_INPUT)
