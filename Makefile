# Everything a fresh machine needs: `make bake` and `make test` create the venvs when missing.
PY ?= python3
VENV := .venv
VENV45 := .venv45
PYV := $(VENV)/bin/python
PYV45 := $(VENV45)/bin/python
SAMPLE ?= sample_blends/cornell_box.blend
OUT ?= build/bake

.PHONY: bake test test-core test-blender test-blender45 bench bench-scale build samples cycles-refs core-demo pictures clean

$(VENV)/.installed: requirements.txt
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q -r requirements.txt
	touch $@

$(VENV45)/.installed: requirements-bpy45.txt
	$(PY) -m venv $(VENV45)
	$(VENV45)/bin/pip install -q -r requirements-bpy45.txt
	touch $@

# The main job: bake the Cornell box sample headless (vertex colours and lightmap), print figures.
bake: $(VENV)/.installed
	mkdir -p $(OUT)
	$(PYV) tools/radiosity_cli.py bake $(SAMPLE) --output $(OUT)/cornell_box_baked.blend --target IMAGE_TEXTURES
	$(PYV) -m core.demo

# The core alone on the built-in Cornell box (no Blender involved).
core-demo: $(VENV)/.installed
	$(PYV) -m core.demo

test: test-core test-blender test-blender45 build

test-core: $(VENV)/.installed
	$(PYV) -m pytest -q tests/core

# The bpy suites run once more if the process died of a signal (a native crash: bpy 4.5.15 has
# crashed about once in six runs, in xatlas, Cycles or an image reload, never in the same test);
# a failing test fails at once, and a crash that repeats fails the second run.
ONCE_MORE_IF_CRASHED = || { rc=$$?; [ $$rc -ge 128 ] || exit $$rc; echo "the suite died of signal $$((rc - 128)); running it once more"; $(1) -m pytest -q tests/blender; }

test-blender: $(VENV)/.installed
	$(PYV) -m pytest -q tests/blender $(call ONCE_MORE_IF_CRASHED,$(PYV))

test-blender45: $(VENV45)/.installed
	$(PYV45) -m pytest -q tests/blender $(call ONCE_MORE_IF_CRASHED,$(PYV45))

# The extension zip: fetch the platform wheels, then Blender's own validate + build.
build: $(VENV)/.installed
	$(PYV) tools/build_extension.py

# Sample scenes are written with Blender 4.5 so that both 4.5 and 5.0 open them without loss.
samples: $(VENV45)/.installed
	$(PYV45) sample_blends/make_samples.py
	$(PYV45) sample_blends/make_office.py --n 2 --out sample_blends/office_2x2.blend

# Cycles references the tests read (cached in tests/data; minutes to an hour each on 2 cores).
cycles-refs: $(VENV)/.installed
	$(PYV) tools/make_cycles_vertex_ref.py
	$(PYV) tools/make_cycles_light_refs.py
	$(PYV) tools/make_cycles_lightmap_ref.py

# Bench-only wheels (pyoidn for Cycles + OIDN) go into .venv on top of requirements.txt.
$(VENV)/.bench-installed: $(VENV)/.installed requirements-bench.txt
	$(VENV)/bin/pip install -q -r requirements-bench.txt
	touch $@

bench: $(VENV)/.bench-installed
	$(PYV) bench/bench_core.py --out docs/bench_core.md
	$(PYV) bench/bench_gather_vs_shoot.py
	$(PYV) bench/bench_vs_cycles.py

# Bake time and memory against scene size: offices of 2k to 1M triangles, end to end through the
# command line in child processes; writes docs/scale.md and docs/scale.png (minutes to an hour).
# SCALE_ARGS passes options on, e.g. make bench-scale SCALE_ARGS="--sizes 1,2 --set method=gauss_seidel".
bench-scale: $(VENV)/.installed
	$(PYV) bench/bench_scale.py $(SCALE_ARGS)

# The README's pictures (docs/pictures/*.png): Cycles renders of our bake beside Cycles' own, and a
# lightmap sheet; about 5 minutes on 2 cores.
pictures: $(VENV)/.installed
	$(PYV) tools/make_pictures.py

clean:
	rm -rf build wheels test_output
