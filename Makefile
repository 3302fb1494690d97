# sgac-vla: `make demo` (the main job) and `make test` (the test suite) each create .venv (Python 3.12) if missing.
VENV := .venv
PLUGIN := plugins/lerobot_env_sgac_libero
ENGINES := plugins/lerobot_strategy_sgac
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml $(PLUGIN)/pyproject.toml $(ENGINES)/pyproject.toml constraints.txt | cksum | cut -d' ' -f1)

.PHONY: demo test lint venv
venv: $(STAMP)

$(STAMP): pyproject.toml $(PLUGIN)/pyproject.toml $(ENGINES)/pyproject.toml constraints.txt
	@test -x $(VENV)/bin/python || $$(scripts/python312.sh) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -c constraints.txt -e '.[all,dev]' -e ./$(PLUGIN) -e ./$(ENGINES)   # the plugins: --env.type=libero_moving, --inference.type=sgac; all: lerobot, libero, ray, pusht, vla-eval; pins: constraints.txt
	@rm -f $(VENV)/.installed-* && touch $@

demo: $(STAMP)
	OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl $(VENV)/bin/sgac-eval

test: $(STAMP)
	$(VENV)/bin/ruff check sgac_vla eval_libero tests benchmarks plugins
	scripts/run_tests.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check .
