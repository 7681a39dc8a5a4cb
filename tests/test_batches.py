"""The batch plan (pdr_core.pipeline.run.length_batches, pdr_core.pipeline.tasks.plan_batches): memory bounded by
samples whatever the number of files, several tasks where the files are many or long, every recording once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pdr_core.pipeline import tasks
from pdr_core.pipeline.run import BATCH_MAX_SAMPLES, length_batches


def _check(groups, lengths, batch_size, max_samples):
    flat = [i for g in groups for i in g]
    assert sorted(flat) == list(range(len(lengths)))  # every recording once
    for g in groups:
        assert len(g) <= batch_size
        assert len(g) == 1 or len(g) * max(lengths[i] for i in g) <= max_samples
    # shortest first: a later batch never holds a recording shorter than an earlier batch's longest
    for a, b in zip(groups, groups[1:]):
        assert max(lengths[i] for i in a) <= min(lengths[i] for i in b)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batches_hold_the_sample_bound_for_any_number_of_files(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 7, 45, 300):
        lengths = [int(x) for x in rng.integers(2_000, 150_000, n)]
        groups = length_batches(lengths, 64, 200_000)
        _check(groups, lengths, 64, 200_000)


def test_two_minute_recordings_at_200_hz_make_batches_of_eight():
    """45 recordings of 24 000 samples: 8 per batch (192 000 padded samples), 6 tasks, where a count of 64 made one
    batch of 45 (1.08 M samples, 2.6 GB)."""
    groups = length_batches([24_000] * 45, 64, BATCH_MAX_SAMPLES)
    assert [len(g) for g in groups] == [8, 8, 8, 8, 8, 5]
    # a recording longer than the bound runs alone; the count still caps short ones
    assert length_batches([300_000, 10, 10], 64, BATCH_MAX_SAMPLES) == [[1, 2], [0]]
    assert [len(g) for g in length_batches([100] * 130, 64, BATCH_MAX_SAMPLES)] == [64, 64, 2]


def test_plan_of_files_follows_their_samples_and_keeps_raw_recordings_apart(monkeypatch):
    files = [Path(f"walk{i}.h5") for i in range(20)] + [Path("export.zip")]
    samples = {f: 30_000 + 1_000 * i for i, f in enumerate(files[:20])}
    monkeypatch.setattr(tasks, "recording_size", lambda f: None if samples.get(f) is None else (samples[f], 200.0))
    plan = tasks.plan_batches(files, {Path("export.zip"): "sensorlogger"}, 64)
    assert plan[-1] == [Path("export.zip")]  # raw: after the sequence files, its length unknown
    seq_groups = plan[:-1]
    assert len(seq_groups) >= 4  # 20 recordings of 30 000-49 000 samples: at most 6 per batch
    lengths = [samples[f] for f in files[:20]]
    _check([[files.index(f) for f in g] for g in seq_groups], lengths, 64, BATCH_MAX_SAMPLES)
    # a file that cannot be read for its length goes with the raw ones (its task reports it)
    samples[files[3]] = None
    plan = tasks.plan_batches(files, {Path("export.zip"): "sensorlogger"}, 64)
    assert plan[-1] == [files[3], Path("export.zip")]


def test_raw_recordings_make_tasks_of_eight(monkeypatch):
    """60 raw walks (their length unknown until imported) make 8 tasks, so that 2 workers both work."""
    monkeypatch.setattr(tasks, "recording_size", lambda f: None)
    files = [Path(f"walk{i}.txt") for i in range(60)]
    plan = tasks.plan_batches(files, {f: "xyz10" for f in files}, 64)
    assert [len(g) for g in plan] == [8] * 7 + [4] and [f for g in plan for f in g] == files
    assert [len(g) for g in tasks.plan_batches(files, {f: "xyz10" for f in files}, 5)][:2] == [5, 5]
