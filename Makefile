# unlight — the two commands a newcomer needs: `make demo` and `make test`.
# `make setup` is idempotent: it creates .venv, installs unlight editable with every stage and
# its test extra (`.[all,test]`), and (as root, where apt-get exists) Debian's libllvm19 for Mitsuba's llvm_ad_rgb and
# chromium for the report's browser test.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.unlight-setup
OUT    ?= demo-out
PYTEST_ARGS ?=

.PHONY: setup demo demo-quick test lint test-slow bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@bash tools/setup-system.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[all,test]'
	@touch $(STAMP)
	@echo "setup: $(VENV) ready ($$($(BIN)/python -c 'import solve.variant as v; print(v.use_variant())' 2>/dev/null || echo 'variant check failed'))"

demo: setup
	$(BIN)/unlight demo --out $(OUT)

demo-quick: setup
	$(BIN)/unlight demo --quick --out $(OUT)

# the style and the types are checked before the tests: ruff (rules in pyproject.toml) and
# mypy --strict on rigs/ and capture/ptp/ ([tool.mypy]); then pytest, slow tests deselected
test: setup lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: setup
	$(BIN)/ruff check --quiet .
	$(BIN)/mypy

test-slow: setup
	$(BIN)/python -m pytest -m slow $(PYTEST_ARGS)

bench: setup
	$(BIN)/python benchmarks/run

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
