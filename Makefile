# The two commands of the README: `make train` (main job) and `make test`.
PY := .venv/bin/python
DATASET ?= datasets/default
CONFIG ?= default

.PHONY: setup train test test-slow dataset lint bench clean

setup:
	@bash scripts/setup.sh

dataset: setup
	@if [ ! -f $(DATASET)/meta/info.json ]; then \
		$(PY) -m cap_torch.sim record --config $(CONFIG) --out $(DATASET) --workers 2; \
	fi

train: dataset
	$(PY) train.py --config $(CONFIG) --dataset=$(DATASET)

test: setup
	$(PY) -m pytest -q --durations=15

# the end-to-end cases marked slow (CI runs them after `make test`)
test-slow: setup
	$(PY) -m pytest -q -m slow --durations=25

lint: setup
	$(PY) -m ruff check .

clean:
	rm -rf runs results .pytest_cache
