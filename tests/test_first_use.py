"""A newcomer's first minutes: the distribution installs under its own name, every command says its version,
bad input gets its own diagnosis and leaves nothing behind, and what the tools write is strict JSON."""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

import pdr_core

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())

# an install hint that names the distribution "pdr" (another project on PyPI): 'pdr[extra]' or "pip install pdr"
STALE_HINT = re.compile(r"(?<![\w-])pdr\[|pip install ['\"]?pdr(?![\w-])")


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
    files = [f for f in _hint_files() if f.name != "test_first_use.py"]
    assert not _stale_hints(files)


def test_the_dask_hint_names_the_distribution():
    from pdr_core.pipeline.cluster import DASK_MISSING

    assert pdr_core.install_hint("dask") in DASK_MISSING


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


# --- strict JSON: a missing figure is null, never NaN or Infinity ----------------------------------------------


def _strict_loads(text: str):
    """``json.loads`` that refuses NaN, Infinity and -Infinity (as a strict parser does)."""
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(f"not JSON: {c}")))


def _has_nan(obj) -> bool:
    if isinstance(obj, float):
        return not math.isfinite(obj)
    if isinstance(obj, dict):
        return any(_has_nan(v) for v in obj.values())
    if isinstance(obj, list):
        return any(_has_nan(v) for v in obj)
    return False


def test_strict_json_writes_null_for_every_non_finite_number():
    from pdr_core import strict_json

    obj = {"a": float("nan"), "b": [1.5, float("inf"), np.float64(-np.inf)], "c": np.array([[1.0, np.nan]]), "d": (np.int64(3), np.bool_(True)), "e": "NaN"}
    text = strict_json.dumps(obj)
    assert _strict_loads(text) == {"a": None, "b": [1.5, None, None], "c": [[1.0, None]], "d": [3, True], "e": "NaN"}
    with pytest.raises(ValueError):
        _strict_loads(json.dumps({"a": float("nan")}))  # the parser above is strict
    with pytest.raises(ValueError):  # a non-finite number that got past the conversion is refused, never written
        strict_json.dumps({"a": object()}, default=lambda o: float("nan"))


@pytest.fixture(scope="module")
def sparse_and_bare(tmp_path_factory):
    """A simulated walk with waypoints only (its dense metrics have no value) and one without a reference."""
    from pdr_core.io.sequence import Reference, write_sequence
    from pdr_core.sim import SimConfig, simulate_walk

    d = tmp_path_factory.mktemp("strict")
    seq, _ = simulate_walk(SimConfig(placement="texting", seed=3, duration_s=30.0, n_turns=2, n_stops=0))
    g = seq.gt
    k = np.arange(0, len(g.t_s), int(4.0 * seq.rate_hz))
    p = g.p_m[k].copy()
    p[:, 2] = np.nan
    seq.gt = Reference(g.t_s[k], p, None, np.ones(len(k), bool), kind="waypoints")
    seq.name = "wp"
    write_sequence(seq, d / "wp.h5")
    bare, _ = simulate_walk(SimConfig(seed=4, duration_s=20.0, n_turns=1, n_stops=0))
    bare.gt, bare.name = None, "bare"
    write_sequence(bare, d / "bare.h5")
    return d


def test_pdr_eval_json_is_strict(sparse_and_bare, tmp_path):
    from click.testing import CliRunner

    from pdr_core.cli import eval_cmd

    d = sparse_and_bare
    res = CliRunner().invoke(eval_cmd, [str(d / "wp.h5"), str(d / "bare.h5"), "--no-model", "--format", "json", "-q"])
    assert res.exit_code == 2  # the recording without a reference is reported, the other evaluated
    assert f"{d / 'bare.h5'}: no reference to evaluate against" in res.stderr
    rep = _strict_loads(res.stdout)
    iekf = next(r for r in rep["recordings"] if r["method"] == "iekf")
    assert iekf["recording"] == "wp" and iekf["ate"] is None and iekf["wp_rmse_aligned"] > 0  # dense metrics: null
    assert rep["averages"] and not _has_nan(rep)
    # the same written to a file
    out = tmp_path / "r.json"
    res = CliRunner().invoke(eval_cmd, [str(d / "wp.h5"), "--no-model", "--format", "json", "-o", str(out), "-q"])
    assert res.exit_code == 0, res.output
    assert _strict_loads(out.read_text())["recordings"][0]["ate"] is None


def test_the_result_file_json_attributes_are_strict(sparse_and_bare, tmp_path):
    import h5py
    from click.testing import CliRunner

    from pdr_core.cli import run_cmd

    res = CliRunner().invoke(run_cmd, [str(sparse_and_bare / "wp.h5"), "--no-model", "--out-dir", str(tmp_path), "-q"])
    assert res.exit_code == 0, res.output
    with h5py.File(tmp_path / "wp.h5") as fh:
        attrs = {k: fh.attrs[k] for k in ("config", "adapter", "init", "metrics", "quality_reasons", "fusion")}
    got = {k: _strict_loads(v) for k, v in attrs.items()}
    assert got["metrics"]["ate"] is None and got["metrics"]["wp_rmse_aligned"] > 0
    assert got["config"]["gate_chi2"] is None  # inf in the paper mode: no gating


def test_sequence_file_attributes_are_strict(tmp_path):
    import h5py

    from pdr_core.io.sequence import read_sequence, write_sequence
    from pdr_core.sim import SimConfig, simulate_walk

    seq, _ = simulate_walk(SimConfig(seed=5, duration_s=20.0, n_turns=1, n_stops=0))
    seq.attrs["own_gyro_bias_rad_s"] = [0.001, float("nan"), float("inf")]
    write_sequence(seq, tmp_path / "s.h5")
    with h5py.File(tmp_path / "s.h5") as fh:
        assert _strict_loads(fh.attrs["own_gyro_bias_rad_s"]) == [0.001, None, None]
    assert read_sequence(tmp_path / "s.h5").attrs["own_gyro_bias_rad_s"] == [0.001, None, None]


def test_a_models_training_metadata_is_strict(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from pdr_core.model.adapter import OnnxAdapter
    from pdr_learn.export import export_onnx
    from pdr_learn.net import NoiseAdapterNet

    path = export_onnx(NoiseAdapterNet(), tmp_path / "m.onnx", rate_hz=200.0, acc_input="linear", extra={"training": {"val_ate": float("nan"), "epochs": 2}})
    assert _strict_loads(OnnxAdapter(path).contract.metadata["training"]) == {"val_ate": None, "epochs": 2}


# --- nothing written after a refusal; Ctrl-C leaves no empty folder ------------------------------------------


@pytest.fixture(scope="module")
def short_walk(tmp_path_factory):
    from pdr_core.io.sequence import write_sequence
    from pdr_core.sim import SimConfig, simulate_walk

    d = tmp_path_factory.mktemp("short")
    seq, _ = simulate_walk(SimConfig(seed=6, duration_s=20.0, n_turns=1, n_stops=0))
    seq.name = "walk"
    write_sequence(seq, d / "walk.h5")
    return d / "walk.h5"


def _invoke(cmd, *args):
    from click.testing import CliRunner

    from pdr_core import cli

    return CliRunner().invoke(getattr(cli, cmd), [str(a) for a in args])


def _garbage(tmp_path) -> Path:
    bad = tmp_path / "in" / "x.h5"
    bad.parent.mkdir()
    bad.write_text("not a recording\n")
    return bad


def _only_error_lines(res, prog: str, bad: Path) -> None:
    assert res.exit_code == 2, res.output
    assert res.stdout == "" and "Traceback" not in res.stderr
    assert res.stderr == f"{prog}: error: {bad}: not an HDF5 file (or truncated)\n"


def test_pdr_eval_writes_no_report_when_no_input_is_usable(tmp_path):
    bad = _garbage(tmp_path)
    res = _invoke("eval_cmd", bad, "--no-model", "-o", tmp_path / "res.md")
    _only_error_lines(res, "pdr-eval", bad)
    assert not (tmp_path / "res.md").exists()
    res = _invoke("eval_cmd", bad, "--no-model", "-o", tmp_path / "new" / "res.md")  # nor its folder
    _only_error_lines(res, "pdr-eval", bad)
    assert not (tmp_path / "new").exists()
    _only_error_lines(_invoke("eval_cmd", bad, "--no-model"), "pdr-eval", bad)  # no empty tables on stdout
    _only_error_lines(_invoke("eval_cmd", bad, "--no-model", "--format", "json"), "pdr-eval", bad)


def test_pdr_eval_report_folder_is_not_created_when_no_input_is_usable(tmp_path):
    pytest.importorskip("plotly")
    bad = _garbage(tmp_path)
    _only_error_lines(_invoke("eval_cmd", bad, "--no-model", "--report", tmp_path / "rep"), "pdr-eval", bad)
    assert not (tmp_path / "rep").exists()


def test_pdr_eval_still_reports_the_usable_inputs(tmp_path, short_walk):
    bad = _garbage(tmp_path)
    res = _invoke("eval_cmd", bad, short_walk, "--no-model", "-o", tmp_path / "sub" / "res.md", "-q")
    assert res.exit_code == 2 and res.stderr == f"pdr-eval: error: {bad}: not an HDF5 file (or truncated)\n"
    assert "| walk | IEKF |" in (tmp_path / "sub" / "res.md").read_text()


def test_pdr_run_creates_no_output_folder_when_no_input_is_usable(tmp_path):
    bad = _garbage(tmp_path)
    _only_error_lines(_invoke("run_cmd", bad, "--no-model", "--out-dir", tmp_path / "new" / "out"), "pdr-run", bad)
    assert not (tmp_path / "new").exists()


def test_the_output_folder_is_created_with_the_first_output(tmp_path, short_walk):
    res = _invoke("run_cmd", short_walk, "--no-model", "--out-dir", tmp_path / "a" / "b", "-q")
    assert res.exit_code == 0, res.output
    assert [p.name for p in (tmp_path / "a" / "b").iterdir()] == ["walk.h5"]


def test_ctrl_c_leaves_no_empty_folder_of_its_own(tmp_path, short_walk, monkeypatch):
    from pdr_core.io.sinks import ResultSink

    def interrupted(self, t_s, est):
        raise KeyboardInterrupt

    monkeypatch.setattr(ResultSink, "append", interrupted)  # after the result file was opened in its folder
    res = _invoke("run_cmd", short_walk, "--no-model", "--out-dir", tmp_path / "a" / "b")
    assert res.exit_code == 130 and res.stderr == "pdr-run: error: interrupted\n", res.output
    assert not (tmp_path / "a").exists()
    # a folder that existed before is kept, empty as it was
    (tmp_path / "kept").mkdir()
    res = _invoke("run_cmd", short_walk, "--no-model", "--out-dir", tmp_path / "kept")
    assert res.exit_code == 130 and (tmp_path / "kept").is_dir() and not list((tmp_path / "kept").iterdir())


# --- the right diagnosis: the importer's own message, a plain sentence for a bad model ----------------------------


def test_a_zip_that_is_no_export_gets_the_importers_message(tmp_path, short_walk):
    import zipfile

    bad = tmp_path / "export.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("readme.md", "not an export")
    imp = _invoke("import_cmd", "sensorlogger", bad, tmp_path / "seqs", "-q")
    said = imp.stderr.strip().split("pdr-import: error: ", 1)[1]
    assert said.startswith(f"{bad}: not a Sensor Logger export")
    for cmd, prog in (("run_cmd", "pdr-run"), ("eval_cmd", "pdr-eval")):
        res = _invoke(cmd, bad, "--no-model", "--out-dir" if cmd == "run_cmd" else "-o", tmp_path / ("o" if cmd == "run_cmd" else "r.md"))
        assert res.exit_code == 2 and res.stderr == f"{prog}: error: {said}\n", res.output
    # among good inputs: reported, the others run
    res = _invoke("run_cmd", bad, short_walk, "--no-model", "--out-dir", tmp_path / "o", "-q")
    assert res.exit_code == 2 and res.stderr == f"pdr-run: error: {said}\n" and (tmp_path / "o" / "walk.h5").is_file()


def test_a_text_file_gets_the_messages_of_the_importers_of_text_files(tmp_path):
    bad = tmp_path / "notes.txt"
    bad.write_text("shopping list\n")
    res = _invoke("run_cmd", bad, "--no-model", "--out-dir", tmp_path / "o")
    assert res.exit_code == 2 and len(res.stderr.splitlines()) == 1 and "HDF5" not in res.stderr
    assert res.stderr.startswith(f"pdr-run: error: {bad}: not an indoor-location-competition path file") and "not a GetSensorData log" in res.stderr
    # a file of a suffix that no importer reads, and a text file named .h5: read as sequence files
    for name in ("x.bin", "x.h5"):
        (tmp_path / name).write_text("not HDF5\n")
        res = _invoke("run_cmd", tmp_path / name, "--no-model", "--out-dir", tmp_path / "o")
        assert res.stderr == f"pdr-run: error: {tmp_path / name}: not an HDF5 file (or truncated)\n"


@pytest.mark.parametrize("content, why", [(b"garbage\n", "the file is damaged, truncated or of another kind"), (b"", "the file is empty")])
def test_an_invalid_model_file_is_one_plain_sentence(tmp_path, short_walk, content, why):
    model = tmp_path / "garbage.onnx"
    model.write_bytes(content)
    for cmd, prog in (("run_cmd", "pdr-run"), ("eval_cmd", "pdr-eval")):
        res = _invoke(cmd, short_walk, "--model", model)
        assert res.exit_code == 2 and res.stderr == f"{prog}: error: {model}: not a loadable ONNX model ({why})\n", res.output


def test_the_library_says_an_invalid_model_in_one_plain_sentence(tmp_path):
    """The adapter itself, not only the commands: no protobuf text from onnxruntime."""
    pytest.importorskip("onnxruntime")
    from pdr_core.model.adapter import load_adapter

    model = tmp_path / "garbage.onnx"
    model.write_bytes(b"\x08\x07garbage that protobuf cannot parse\n")
    with pytest.raises(pdr_core.InputError) as e:
        load_adapter(model)
    assert str(e.value) == f"{model}: not a loadable ONNX model (the file is damaged, truncated or of another kind)"


# --- what the importer said: pdr-run on a raw recording prints pdr-import's notices -----------------------------


def test_pdr_run_on_a_raw_export_prints_the_importers_notices(tmp_path):
    from test_import_sensorlogger import synthetic_export

    export = synthetic_export(tmp_path / "export", duration_s=20.0, gyro_hole_s=(4.0, 6.0))
    (export / "Orientation.csv").unlink()  # an export without the phone's orientation
    imp = _invoke("import_cmd", "sensorlogger", export, tmp_path / "seq.h5")
    assert imp.exit_code == 0, imp.output
    said = [ln.split(": notice: ", 1)[1] for ln in imp.stderr.splitlines() if ": notice: " in ln]
    assert any("synchronised: Gyroscope: 1 gap(s), longest 2.0" in n for n in said), said  # a repair
    assert any("no phone orientation" in n and "yaw 0" in n for n in said), said  # the start it implies
    run = _invoke("run_cmd", export, "--no-model", "--out-dir", tmp_path / "o")
    assert run.exit_code == 0, run.output
    for n in said:  # the same lines, each once
        assert run.stderr.count(f"pdr-run: notice: {n}\n") == 1, (n, run.stderr)
    quiet = _invoke("run_cmd", export, "--no-model", "--out-dir", tmp_path / "q", "-q")
    assert "notice" not in quiet.stderr


# --- one library call: pdr_core.track, and the README's example run as written ------------------------------------


def _readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S)


def test_the_readme_library_example_runs_as_written(monkeypatch, capsys):
    """The README's Python block, extracted and run from the checkout's root (as in a fresh clone): it tracks the
    bundled recording and prints what its comments say."""
    pytest.importorskip("onnxruntime")
    [block] = _readme_python_blocks()
    monkeypatch.chdir(REPO)
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("ok | ") and re.fullmatch(r"ok \| \d+ m in [\d.]+ s, mean speed [\d.]+ m/s", out[0]), out
    assert re.fullmatch(r"ATE \d+\.\d\d m", out[1]), out
    walk = scope["walk"]
    assert scope["p_w"].shape == (len(scope["t_s"]), 3) and np.all(np.isfinite(scope["p_w"]))
    assert walk.metrics["ate"] < 3.0 and walk.status == "ok"


def test_track_takes_a_raw_recording_and_says_what_the_importer_said(tmp_path):
    from pdr_core.model.adapter import load_adapter
    from test_import_sensorlogger import synthetic_export

    export = synthetic_export(tmp_path / "export", duration_s=20.0, gyro_hole_s=(4.0, 6.0))
    (export / "Orientation.csv").unlink()
    walk = pdr_core.track(export, model=load_adapter(None))
    assert walk.status == "ok" and walk.metrics is None and walk.p_w.shape == (len(walk.t_s), 3)
    assert walk.summary["verdict"].startswith(("ok", "suspect"))
    assert any("no phone orientation" in n for n in walk.notices) and any("Gyroscope: 1 gap(s)" in n for n in walk.notices)
    with pytest.raises(pdr_core.InputError, match="no such file or folder"):
        pdr_core.track(tmp_path / "missing.zip")
    (tmp_path / "notes.txt").write_text("shopping list\n")
    with pytest.raises(pdr_core.InputError, match="notes.txt: not an indoor-location-competition path file"):
        pdr_core.track(tmp_path / "notes.txt", model=load_adapter(None))
