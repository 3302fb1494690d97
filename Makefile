# sgac-vla: `make demo` (the main job) and `make test` (the test suite) each create .venv (Python 3.12) if missing.
VENV := .venv
PLUGIN := plugins/lerobot_env_sgac_libero
ENGINES := plugins/lerobot_strategy_sgac
BROWSER := /usr/bin/chromium-headless-shell
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml $(PLUGIN)/pyproject.toml $(ENGINES)/pyproject.toml constraints.txt | cksum | cut -d' ' -f1)

.PHONY: demo test lint venv docs
venv: $(STAMP)

$(STAMP): pyproject.toml $(PLUGIN)/pyproject.toml $(ENGINES)/pyproject.toml constraints.txt
	@test -x $(VENV)/bin/python || $$(scripts/python312.sh) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -c constraints.txt -e '.[all,dev,docs]' -e ./$(PLUGIN) -e ./$(ENGINES)   # the plugins: --env.type=libero_moving, --inference.type=sgac; all: lerobot, libero, ray, pusht, vla-eval; pins: constraints.txt
	@rm -f $(VENV)/.installed-* && touch $@

demo: $(STAMP)
	OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl $(VENV)/bin/sgac-eval

test: $(STAMP) $(BROWSER)
	$(MAKE) --no-print-directory docs
	$(VENV)/bin/ruff check sgac_vla eval_libero tests benchmarks plugins
	scripts/run_tests.sh

# The site (mkdocs.yml) into site/; --strict: any warning (a broken link or anchor, a docstring that names a parameter
# the signature lacks) is an error.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

# The headless browser tests/test_docs.py checks the built site with: Debian's, since playwright's own download
# (`playwright install chromium`) is not reachable from this project's machines. Installed when missing and root.
$(BROWSER):
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium-headless-shell; \
	else \
	  echo "tests/test_docs.py needs a headless Chromium: install Debian's chromium-headless-shell, or set SGAC_CHROMIUM" >&2; \
	  test -n "$$SGAC_CHROMIUM"; \
	fi

lint: $(STAMP)
	$(VENV)/bin/ruff check .
