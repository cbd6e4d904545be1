# instlod: `make demo` bakes and shows the bundled tower; `make test` runs the tests.
# Both install what is missing first (the shared `setup` target), so either works as the first
# command on a fresh Debian/Ubuntu machine.

PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
INSTLOD = $(VENV)/bin/instlod
STAMP   = $(VENV)/.instlod-setup
OUT    ?= out
# The Khronos glTF-Validator (npm, Apache-2.0), pinned: the export tests validate every glTF with it.
TOOLS  ?= .tools
GLTF_VALIDATOR_VERSION = 2.0.0-dev.3.10
VALIDATOR = $(TOOLS)/node_modules/gltf-validator/package.json

.PHONY: setup demo test bench assets bake-assets clean

setup: $(STAMP) $(VALIDATOR)

# System library: software OpenGL (OSMesa) for headless imposter rendering; libGL for pymeshlab.
# Python: a virtual environment with the runtime, the bake extra, the tests and the benchmarks.
$(STAMP): pyproject.toml setup.py runtime/native/*.cpp runtime/native/*.h
	@if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then \
	  echo "installing libosmesa6 (software OpenGL)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 libgl1 libopengl0 >/dev/null; \
	fi
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[bake,test,benchmarks]"
	@touch $(STAMP)

# Installed once into $(TOOLS) (not the repository's node_modules); an installed validator is never
# fetched again, so setup works offline once it has run. Without npm, or offline on the first run, setup
# goes on with a warning and `make test` (INSTLOD_REQUIRE_VALIDATOR=1) stops at the export tests.
$(VALIDATOR):
	@if command -v npm >/dev/null 2>&1; then \
	  echo "installing gltf-validator $(GLTF_VALIDATOR_VERSION) into $(TOOLS)"; \
	  npm install --prefix $(TOOLS) --no-audit --no-fund --loglevel=error gltf-validator@$(GLTF_VALIDATOR_VERSION) >/dev/null \
	    || echo "instlod: warning: could not install gltf-validator (offline?); the export tests need it"; \
	else \
	  echo "instlod: warning: npm not found: gltf-validator not installed; the export tests need it (Node 18+)"; \
	fi

# Everything lands in out/ (assets/demo_scene.json points at ../out/*.lodpack); build/ is setuptools'.
demo: setup
	$(INSTLOD) bake assets/tower.glb -o out/tower.lodpack
	$(INSTLOD) info out/tower.lodpack
	$(INSTLOD) preview out/tower.lodpack -o out/tower-sheet.png
	$(INSTLOD) bake assets/tree.glb -o out/tree.lodpack -q
	$(INSTLOD) bake assets/house.glb -o out/house.lodpack -q
	$(INSTLOD) render assets/demo_scene.json -o out/demo.png --lod-colors-out out/demo-lod.png --json
	@echo "contact sheet: out/tower-sheet.png; frame: out/demo.png; LOD colours: out/demo-lod.png"

# INSTLOD_REQUIRE_NATIVE=1: the tests stop at once if the compiled tracer was not built;
# INSTLOD_REQUIRE_VALIDATOR=1: the export tests fail (instead of skipping) without gltf-validator.
test: setup
	INSTLOD_REQUIRE_NATIVE=1 INSTLOD_REQUIRE_VALIDATOR=1 $(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/bench_bake.py
	$(PY) benchmarks/bench_runtime.py

# CI recipe: bake every asset under assets/ into $(OUT)/packs/ (content-cached; exits 6 if any fails).
# With SCENE=scene.json: bake, scene-aware, the packs that scene names (from the assets named after
# them) into the paths the scene expects, holding only what its camera can select (docs/cli.md).
bake-assets: setup
ifdef SCENE
	$(INSTLOD) bake assets/ --for-scene $(SCENE) -j 2
else
	$(INSTLOD) bake assets/ -o $(OUT)/packs/ -j 2
endif

# Regenerate the bundled meshes from code.
assets: setup
	$(PY) assets/make_assets.py --out assets

clean:
	rm -rf $(OUT) .pytest_cache
