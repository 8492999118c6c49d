# The README's commands. `make serve` and `make test` set up everything they need.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup model serve demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

model: $(STAMP)  ## build the default model if absent (models/default.npz)
	$(BIN)/python -c "from service.core.model import ensure_model; ensure_model()"

serve: model  ## run the service on http://127.0.0.1:8000 (FACETRACK_* env configures it)
	$(BIN)/facetrack serve

test: model  ## the test suite (CI runs this)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check service client tests bench

clean:
	rm -rf $(VENV) models out *.egg-info
