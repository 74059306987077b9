VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: demo test lint docs tutorials bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	# torch first: the CPU wheel on disk; a bare 'torch' would pull a multi-GB CUDA build.
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e ".[dev,docs]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cvptools demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	@seed=$${SEED:-$$(date +%s)}; echo "random test order: SEED=$$seed (make test SEED=$$seed repeats it)"; \
	$(PY) -m pytest -q -p randomly --randomly-seed=$$seed; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

lint: $(STAMP)
	$(VENV)/bin/ruff check .

docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict

tutorials: $(STAMP)
	$(PY) tutorials/build.py

bench: $(STAMP)
	$(PY) benchmarks/forward.py

clean:
	rm -rf $(VENV) build *.egg-info site
