"""Orchestration, the layer under the commands: the initial state (:mod:`.init`), whole-recording batched runs
(:mod:`.run`), streamed runs of long recordings (:mod:`.stream`), the evaluation of many recordings
(:mod:`.evaluate`), and the executors that run the commands' tasks here or on a Dask cluster (:mod:`.cluster`)."""
