# Two commands do everything on a fresh machine: `make demo` and `make test`.
# Each one sets up what it needs first: a venv in .venv, the package, the GL libraries.
VENV ?= .venv
PY := $(VENV)/bin/python
PFS := $(VENV)/bin/pfs
DEMO := out/demo

.PHONY: setup gl demo test test-slow lint bench clean

setup: gl $(VENV)/.installed

gl:
	@bash .ci/install-gl.sh

$(VENV)/.installed: pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt -e ".[dev,train]"
	@touch $@

demo: setup
	$(PFS) render-views samples/horse.obj --out $(DEMO)/views
	$(PFS) predict samples/photos/horse_00.jpg samples/horse.obj --bbox 206,157,153,203 \
		--overlay-dir $(DEMO) --out $(DEMO)/horse_00_pose.json
	$(PFS) overlay samples/photos/horse_00.jpg samples/horse.obj --pose samples/photos/horse_00.json \
		--out $(DEMO)/horse_00_ground_truth.png --side-by-side
	@echo "demo outputs in $(DEMO)/: views/, horse_00_pose.json, horse_00_overlay.png (predicted), horse_00_ground_truth.png"

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

lint: setup
	$(VENV)/bin/ruff check pfs_cli weights_tools tests benchmarks docs/make_figures.py

clean:
	rm -rf out .pytest_cache
