# Two-command setup: `make demo` and `make test`. Both build .venv/ on first use.
VENV := .venv
STAMP := $(VENV)/.cellsight-installed
TEST_STAMP := $(VENV)/.cellsight-test-installed
DEMO_DIR := demo_out

.PHONY: demo test install train-env baseline-env lint bench clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh
	@touch $(STAMP)

$(TEST_STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh --test
	@touch $(STAMP) $(TEST_STAMP)

install: $(STAMP)

train-env: $(STAMP)
	bash scripts/setup.sh --train

# Optional YOLO11n-seg baseline (`cellsight bench yolo-baseline`) in its own venv: ~6 GB, never in .venv.
BASELINE_STAMP := .venv-baseline/.cellsight-baseline-installed

$(BASELINE_STAMP): scripts/setup_baseline.sh
	bash scripts/setup_baseline.sh
	@touch $(BASELINE_STAMP)

baseline-env: $(BASELINE_STAMP)

demo: $(STAMP)
	bash scripts/demo.sh $(DEMO_DIR)

test: $(TEST_STAMP)
	$(VENV)/bin/python -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests

bench: $(STAMP)
	$(VENV)/bin/cellsight bench sim --out bench_out/sim

clean:
	rm -rf $(DEMO_DIR) bench_out
