# The two commands of the README. Each creates .venv when it is missing, installs the
# CPU build of torch 2.13.0 first (so that no CUDA build is pulled in), then the project.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stackarena-installed
ROOT ?= arena

.PHONY: demo test lint typecheck clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

# The main job on the embedded defaults (local Ray, SQLite under $(ROOT)/): a small real
# sweep of MADDPG and ST-MADDPG (both leaders) on cartpoles, a cross-seed round-robin,
# a match against the scripted balancer, a ladder across training time, best responses
# against the player-0 agents and the ratings, then the report (HTML and PDF).
# Rerunning it resumes: finished runs and stored games are skipped.
demo: $(STAMP)
	$(BIN)/platform demo cartpoles --games 3
	$(BIN)/platform sweep cartpoles --lambda 1 --seeds 3 --steps 5000 \
	  --set warmup_steps=1000 --set checkpoint_every=1000 --set hidden=64,64 \
	  --workers 2 --root $(ROOT) --name demo
	$(BIN)/platform runs demo --root $(ROOT)
	$(BIN)/platform tournament round-robin demo --games 20 --root $(ROOT)
	$(BIN)/platform tournament heuristic demo --opponent balancer --role 0 --games 20 --root $(ROOT)
	$(BIN)/platform tournament ladder demo --every 2000 --games 4 --root $(ROOT)
	$(BIN)/platform exploit demo --role 0 --steps 3000 --games 10 --root $(ROOT)
	$(BIN)/platform ratings demo --root $(ROOT)
	$(BIN)/platform tournament list --root $(ROOT)
	$(BIN)/platform report demo --root $(ROOT) --out $(ROOT)/reports

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python tools/layers.py

typecheck: $(STAMP)
	$(BIN)/python tools/typecheck.py

test: lint typecheck
	$(BIN)/python -m pytest -q -n auto --dist loadgroup --durations=15

clean:
	rm -rf $(VENV) $(ROOT) .pytest_cache .typecheck
