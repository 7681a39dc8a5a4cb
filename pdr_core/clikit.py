"""What the commands share of click: the command class whose errors are one line, the guard that turns errors into
exit codes, the version and cluster options, the progress bar (``pdr_core.cli``, ``pdr_learn.cli``).

Bad input -> one line on stderr naming the file and the problem, exit code 2; an internal error -> one
line with a hint to report it, exit code 1 (``PDR_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys

import click

from pdr_core.about import DISTRIBUTION, install_hint
from pdr_core.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, InputError


def _fail(prog: str, msg: str, code: int) -> None:
    click.echo(f"{prog}: error: {msg}", err=True)
    sys.exit(code)


class Command(click.Command):
    """A click command whose usage errors are one line ``PROG: error: problem (see PROG --help)``, exit 2."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as e:
            click.echo(e.ctx.get_help() if e.ctx is not None else str(e), err=True)
            sys.exit(EXIT_BAD_INPUT)
        except click.UsageError as e:
            _fail(self.name, f"{e.format_message()} (see {self.name} --help)", EXIT_BAD_INPUT)
        except click.ClickException as e:
            _fail(self.name, e.format_message(), e.exit_code)
        except click.exceptions.Abort:
            _fail(self.name, "interrupted", 130)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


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
            except BrokenPipeError:  # the reader of stdout went away (e.g. piped into head)
                with contextlib.suppress(OSError):
                    sys.stdout = open(os.devnull, "w")
                sys.exit(EXIT_INTERNAL)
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

    items = items if hasattr(items, "__len__") else list(items)
    return tqdm(items, desc=desc, unit="file", file=sys.stderr, disable=None if len(items) > 1 else True, leave=False)


def with_options(options):
    def deco(fn):
        for o in reversed(options):
            fn = o(fn)
        return fn

    return deco


# the options that run a command's tasks on a Dask cluster (pdr_core.pipeline.cluster, docs/cluster.md)
CLUSTER_OPTIONS = [
    click.option("--workers", type=click.IntRange(min=0), default=None, metavar="N", help=f"Run on a local Dask cluster of N single-threaded worker processes ({install_hint('dask')}); 0: in this process. Same results as without."),
    click.option("--scheduler", metavar="ADDRESS", default=None, help="Run on an existing Dask cluster (e.g. tcp://host:8786; default $DASK_SCHEDULER_ADDRESS, unless --workers is given). Its workers must see the inputs, the outputs and the model at the same paths."),
]


def version_option(prog: str):
    """``--version``: ``PROG VERSION (DISTRIBUTION)``, the installed distribution's version (importlib.metadata)."""
    return click.version_option(package_name=DISTRIBUTION, prog_name=prog, message="%(prog)s %(version)s (%(package)s)", help="Show the version and exit.")



def stderr_line(line: str) -> None:
    """One line on stderr, through click (the ``echo`` the commands give the pipeline)."""
    click.echo(line, err=True)


def progress_factory(unit: str = "file"):
    """A ``progress`` of :func:`pdr_core.pipeline.tasks.run_files`: ``(total, desc) -> bar`` on stderr (hidden when
    stderr is not a terminal)."""
    from tqdm import tqdm

    return lambda n, desc: tqdm(total=n, desc=desc, unit=unit, file=sys.stderr, disable=None, leave=False)
