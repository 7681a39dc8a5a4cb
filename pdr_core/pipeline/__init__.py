"""Orchestration, the layer under the commands: the initial state (:mod:`.init`), whole-recording batched runs
(:mod:`.run`), streamed runs of long recordings (:mod:`.stream`) and the evaluation of many recordings
(:mod:`.evaluate`)."""
