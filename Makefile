# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Each creates .venv with Python 3.11 if missing and installs the pinned project into it.

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.skel-installed
OUT    ?= out

.PHONY: venv test test-fast test-blender-versions demo bench extension clean

venv: $(STAMP)

# The bpy module links against these X11/GL libraries even when it runs headless.
SYSLIBS := libX11.so.6 libXrender.so.1 libXfixes.so.3 libXi.so.6 libxkbcommon.so.0 libSM.so.6 libGL.so.1 libEGL.so.1
DEBS    := libx11-6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libsm6 libgl1 libegl1

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; on Debian: apt-get install python3.11 python3.11-venv" >&2; exit 2; }
	@missing=""; for lib in $(SYSLIBS); do /sbin/ldconfig -p | grep -q "$$lib" || missing="$$missing $$lib"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing system libraries for bpy:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(DEBS); \
	  else echo "error: bpy needs$$missing; on Debian: sudo apt-get install $(DEBS)" >&2; exit 2; fi; \
	fi
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test,blender,dask]'
	@touch $@

# Two processes by default (pytest-xdist; TEST_WORKERS=0 runs in one): a file's tests stay in
# one process, and the Blender suite too (tests/conftest.py groups them).
TEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadgroup)

test: $(STAMP)
	$(PY) -m pytest $(XDIST) $(PYTEST_ARGS)

# The loop to run while editing (under 2 minutes on 2 cores): everything but the tests marked slow
# (tests/conftest.py names them, with their times) and the Blender suite. `make test` and CI still
# run everything.
test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow and not blender" $(XDIST) $(PYTEST_ARGS)

# tests/blender under bpy 4.2.23, 4.5.15 and 5.0.1 (or BPY_VERSIONS="..."), one venv per version
# outside the checkout (BPY_VENVS, default ~/.cache/skel-bpy). Not part of `make test` or CI.
test-blender-versions:
	.ci/test-blender-versions

demo: $(STAMP)
	$(VENV)/bin/skel demo --out $(OUT)

bench: $(STAMP)
	$(PY) bench/run_all.py

extension: $(STAMP)
	$(PY) build.py --out dist

clean:
	rm -rf build dist $(OUT) .pytest_cache
