# Two commands for users: `make test` and `make demo`. Both build .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test test-slow demo reproduce lint install kernel bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# constraints.txt pins the CPU build of torch; pyproject keeps a loose range.
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

# Builds (or loads from the cache) the compiled Riccati, Kalman and closed-loop kernels first,
# so the suite runs both paths of each and a broken kernel build fails here instead of
# falling back quietly.
kernel: $(STAMP)
	$(BIN)/python -c 'import bcr_torch.control.riccati_kernel as k; k.load()'
	$(BIN)/python -c 'import bcr_torch.inference._kalman_kernel as k; k.load()'
	$(BIN)/python -c 'import bcr_torch.running.loop_kernel as k; k.load()'

test: lint kernel
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

demo: $(STAMP)
	$(BIN)/bcr reproduce --quick

reproduce: $(STAMP)
	$(BIN)/bcr reproduce

bench: $(STAMP)
	$(BIN)/bcr bench riccati
	$(BIN)/bcr bench inference
	$(BIN)/bcr bench loop

clean:
	rm -rf $(VENV) build *.egg-info
