"""A newcomer's first minutes: the distribution installs under its own name, every command says its version,
bad input gets its own diagnosis and leaves nothing behind, and what the tools write is strict JSON."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

import pdr_core

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())

# an install hint that names the distribution "pdr" (another project on PyPI): 'pdr[extra]' or "pip install pdr"
STALE_HINT = re.compile(r"(?<![\w-])pdr\[|pip install ['\"]?pdr(?![\w-])")
# the Dask hint of pdr_core.pipeline.cluster (DASK_MISSING) still names "pdr"
PENDING = {"pdr_core/pipeline/cluster.py"}


def _hint_files() -> list[Path]:
    files = [REPO / "README.md", REPO / "Makefile", *sorted((REPO / "docs").glob("*.md"))]
    for pkg in ("pdr_core", "pdr_learn", "tests", "scripts", "examples", "benchmarks"):
        files += sorted((REPO / pkg).rglob("*.py"))
    return [f for f in files if f.is_file()]


def _stale_hints(files) -> list[str]:
    return [f"{f.relative_to(REPO)}:{i}: {line.strip()}" for f in files for i, line in enumerate(f.read_text().splitlines(), 1) if STALE_HINT.search(line)]


def test_the_distribution_is_not_named_pdr():
    name = PYPROJECT["project"]["name"]
    assert name.lower().replace("_", "-") != "pdr"
    assert name == pdr_core.DISTRIBUTION
    assert pdr_core.install_hint("dask") == f"pip install '{name}[dask]'"
    # the import packages and the commands keep their names
    assert PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"] == ["pdr_core*", "pdr_learn*"]
    assert set(PYPROJECT["project"]["scripts"]) == {"pdr-import", "pdr-run", "pdr-eval", "pdr-train"}
    # the extras the Makefile installs exist
    make = (REPO / "Makefile").read_text()
    extras = re.search(r"-e '\.\[([\w,]+)\]'", make).group(1).split(",")
    assert set(extras) <= set(PYPROJECT["project"]["optional-dependencies"])


def test_the_licence_is_an_spdx_expression():
    """A TOML table ``license = {text = ...}`` is deprecated by setuptools (77 and later read the SPDX string)."""
    assert PYPROJECT["project"]["license"] == "MIT"
    assert any(r.replace(" ", "").startswith("setuptools>=") and int(r.split(">=")[1].split(".")[0]) >= 77 for r in PYPROJECT["build-system"]["requires"])


def test_the_stale_hint_pattern_is_not_vacuous():
    assert STALE_HINT.search("pip install 'pdr[dask]'") and STALE_HINT.search("pip install pdr")
    assert not STALE_HINT.search(f"{pdr_core.install_hint('dask')}") and not STALE_HINT.search("pip install pdr-iekf")
    assert not STALE_HINT.search("step_heading_pdr[init.index :]")


def test_no_install_hint_names_pdr():
    files = [f for f in _hint_files() if str(f.relative_to(REPO)) not in PENDING and f.name != "test_first_use.py"]
    assert not _stale_hints(files)


@pytest.mark.xfail(strict=True, reason="pdr_core.pipeline.cluster.DASK_MISSING still says pip install 'pdr[dask]'")
def test_the_dask_hint_names_the_distribution():
    assert not _stale_hints([REPO / p for p in sorted(PENDING)])


# --- every command says its version; the help says what the defaults are ----------------------------------


def _commands():
    from pdr_core.cli import eval_cmd, import_cmd, run_cmd
    from pdr_learn.cli import train_cmd

    return {"pdr-import": import_cmd, "pdr-run": run_cmd, "pdr-eval": eval_cmd, "pdr-train": train_cmd}


def _flat(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize("prog", ["pdr-import", "pdr-run", "pdr-eval", "pdr-train"])
def test_every_command_says_the_installed_version(prog):
    from importlib.metadata import version

    from click.testing import CliRunner

    res = CliRunner().invoke(_commands()[prog], ["--version"])
    assert res.exit_code == 0, res.output
    assert res.output == f"{prog} {version(pdr_core.DISTRIBUTION)} ({pdr_core.DISTRIBUTION})\n"
    assert version(pdr_core.DISTRIBUTION) == PYPROJECT["project"]["version"] == pdr_core.__version__
    assert "--version" in CliRunner().invoke(_commands()[prog], ["--help"]).output


def test_pdr_run_help_names_the_default_model_that_really_runs():
    from click.testing import CliRunner

    from pdr_core.cli import default_model, pick_adapter

    help_text = _flat(CliRunner().invoke(_commands()["pdr-run"], ["--help"]).output)
    assert "Default: the shipped velocity model, models/velocity.onnx, which runs the velocity mode" in help_text
    assert "Without --model, the shipped velocity model (models/velocity.onnx) runs the velocity mode" in help_text
    # what the code does without --model and --mode
    assert default_model() == REPO / "models" / "velocity.onnx"
    assert pick_adapter(None, False, True, None).mode == "velocity"


def test_pdr_eval_format_is_described():
    from click.testing import CliRunner

    help_text = _flat(CliRunner().invoke(_commands()["pdr-eval"], ["--help"]).output)
    described = help_text.split("--format [markdown|csv|json]")[1].split("--output")[0]
    assert "markdown (a table per recording and method" in described and "json (an object with 'recordings' and 'averages'" in described
