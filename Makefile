# Set-up, demo and tests on a fresh machine. `make demo` and `make test` are the two
# commands README gives; both set up .venv first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# A CPU build on CPU machines; on a GPU machine: make setup TORCH_SPEC="torch==2.13.0 --index-url ..."
TORCH_SPEC ?= torch==2.13.0
export MUJOCO_GL ?= egl

.PHONY: setup demo test lint strips bench benchmark clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q $(TORCH_SPEC)
	$(BIN)/pip install -q -e ".[dev]"
	$(BIN)/python -m envs.check_gl
	touch $@

# Memory at work, end to end in minutes (recipes/demo.py): expert demos of a memory task,
# MemoryVLA and the reactive policy trained side by side, both tested on held-out seeds
# (success with intervals, videos and the memory-attention figure).
demo: setup
	$(BIN)/python recipes/demo.py

# one test process per core (pytest-xdist), each on one thread (tests/conftest.py)
test: setup
	$(BIN)/python -m pytest -q -n auto --durations=25

lint: setup
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

# README's frame strips, one per task
strips: setup
	for t in $$($(BIN)/python -c "import envs; print(' '.join(envs.TASKS))"); do \
	  $(BIN)/python recipes/render_episode.py task=$$t seed=1 image_size=96 out=videos/$$t.gif strip=docs/strips/$$t.png strip_frames=6 || exit 1; \
	done

bench: setup
	$(BIN)/python recipes/bench_experts.py
	$(BIN)/python recipes/bench_env_speed.py
	$(BIN)/python recipes/bench_policy_speed.py

# The temporal benchmark (CPU preset), published into results/: the main table, then the ablations
benchmark: setup
	$(BIN)/python recipes/benchmark.py table=main publish=true
	$(BIN)/python recipes/benchmark.py table=ablations publish=true

clean:
	rm -rf $(VENV) data videos outputs runs
