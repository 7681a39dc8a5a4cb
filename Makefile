# Quick start:  make demo   (set up, then track the bundled demo recording)
#               make test   (set up, then run the test suite)
#               make test-fast  (the tests without the development recordings or the slow ones)
# Both create the virtual environment .venv on first use. torch==2.13.0 (CPU build) is installed before the
# package so that the package's torch range is already satisfied and no CUDA build is pulled in.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.pdr-installed

.PHONY: setup demo test test-fast clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[learn,test,plot,report,export,fast]'
	touch $(STAMP)

demo: setup
	$(BIN)/python -m pdr_core.demo

test: setup
	$(BIN)/python -m pytest

# the slice to run while editing: no development recordings, no test marked slow (about 6-7 min here, 15-18 for all)
test-fast: setup
	$(BIN)/python -m pytest -m "not slow and not realdata"

clean:
	rm -rf $(VENV) out .pytest_cache
