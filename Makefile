# Two commands do everything on a fresh machine:
#   make train   set up .venv (first time) and train the default TVAE on simulated flights
#   make test    set up .venv (first time) and run the test suite (what CI runs)
# the first Python 3.11–3.13 on PATH (3.11 first: the CPU torch wheel lies on disk for it)
PY      ?= $(shell for p in python3.11 python3.12 python3.13 python3; do \
             $$p -c 'import sys; sys.exit(not (3, 11) <= sys.version_info < (3, 14))' \
             2>/dev/null && echo $$p && break; done)
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
TORCH   ?= torch==2.13.0

.PHONY: setup train test test-py lint bench ui clean paper-sim real-mpi sim2real sim2real-cv data-size

setup: $(STAMP)

# torch first, from the CPU wheel (an unpinned torch resolves to a multi-GB CUDA build); then the
# project with its extras (postgres: the driver for sweep studies on PostgreSQL); editable in
# compat mode, a path on sys.path, so that Hydra finds the hydra_plugins namespace (its scan does
# not see setuptools' default editable finder) when tvae-train runs from any folder.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e ".[dev,onnx,serve,postgres]" \
	  --config-settings editable_mode=compat
	touch $(STAMP)

train: $(STAMP)
	$(BIN)/tvae-train $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# the test suite on another supported Python, in a venv of its own, e.g.
#   make test-py PY=python3.12      (PyPI's torch wheel for it is a large CUDA build)
test-py:
	$(MAKE) test PY=$(PY) VENV=.venv-$(notdir $(PY))

lint: $(STAMP)
	$(BIN)/ruff check .

# The LSTM's training: 100 epochs (its epoch costs ~5x a TVAE epoch on CPU), the checkpoint and
# early stopping on its validation roll-out error (its loss is the teacher-forced one-step NLL).
LSTM    := model=lstm trainer.max_epochs=100 callbacks.model_checkpoint.monitor=val/err_mean

# the paper's simulated comparison: train the four models and the paper's physics variant,
# then one table + figures.
paper-sim: $(STAMP)
	$(BIN)/tvae-train -m experiment=paper_sim model=tvae,tvae_ci,physics,physics_paper $(ARGS)
	$(BIN)/tvae-train experiment=paper_sim $(LSTM) $(ARGS)
	$(BIN)/tvae-compare experiment_tag=paper_sim

# the MPI recordings: four models + a TVAE trained with missing/outlier augmentation; the
# comparison and the robustness table (dropped / outlier observations in the given past)
real-mpi: $(STAMP)
	$(BIN)/tvae-train -m experiment=real_mpi model=tvae,tvae_ci,physics $(ARGS)
	$(BIN)/tvae-train experiment=real_mpi model=tvae data.missing_rate=0.2 \
	  data.outlier_rate=0.02 +tags.variant=tvae_aug $(ARGS)
	$(BIN)/tvae-train experiment=real_mpi $(LSTM) $(ARGS)
	$(BIN)/tvae-compare experiment_tag=real_mpi data=real \
	  "robustness=[[0,0],[0.1,0],[0.3,0],[0,0.01],[0,0.05]]"

# Pre-train on simulation shaped like the MPI recordings (its table height: the physics fit to
# their training flights, ±1 cm), fine-tune on those flights, and compare on the same 32 test
# flights with physics and the models `make real-mpi` trained from scratch (run that first:
# `make real-mpi sim2real`). Outputs under outputs/sim2real/ (Hydra resolves ${paths.root_dir}).
S2R     := $${paths.root_dir}/outputs/sim2real
TABLE_Z  = $$($(BIN)/python -c "from tvae.checkpoint import read_checkpoint; \
             from tvae.config import repo_root; \
             ckpt = read_checkpoint(repo_root() + '/outputs/sim2real/physics/checkpoints/best.ckpt'); \
             z = ckpt['hyper_parameters']['config']['table_z']; \
             print(f'[{z - 0.01:.4f},{z + 0.01:.4f}]')")
sim2real: $(STAMP)
	$(BIN)/tvae-train experiment=real_mpi model=physics 'hydra.run.dir=$(S2R)/physics' $(ARGS)
	$(BIN)/tvae-train experiment=sim2real_pretrain 'hydra.run.dir=$(S2R)/pretrain' \
	  "data.simulator.physics.table_z=$(TABLE_Z)" $(ARGS)
	$(BIN)/tvae-train experiment=sim2real 'hydra.run.dir=$(S2R)/finetune' $(ARGS)
	$(BIN)/tvae-compare experiment_tag=real_mpi data=real reference=physics \
	  'hydra.run.dir=$(S2R)/compare'

# k-fold cross-validation (FOLDS = 5) over all 158 recordings (k trainings per model; every
# flight a test flight once) of the fine-tuned TVAE (pre-trained by `make sim2real`), TVAE from
# scratch, physics and LSTM; one table with intervals, the error ratios to physics (ratios.md).
# $(call CV,<folder>,<name>,<overrides>); $(call RESULTS,<folder>,<extra model>,<name suffix>)
FOLDS   ?= 5
CV       = $(BIN)/tvae-cv eval.folds=$(FOLDS) 'hydra.run.dir=$(S2R)/$(1)/$(2)' $(3) $(ARGS)
RESULTS  = $(foreach m,tvae_sim2real tvae physics $(2),'+results.$(m)$(3)=$(S2R)/$(1)/$(m)/results.json')
sim2real-cv: $(STAMP)
	$(call CV,cv,tvae_sim2real,experiment=sim2real)
	$(call CV,cv,tvae,experiment=real_mpi model=tvae)
	$(call CV,cv,physics,experiment=real_mpi model=physics)
	$(call CV,cv,lstm,experiment=real_mpi $(LSTM))
	$(BIN)/tvae-compare $(call RESULTS,cv,lstm) reference=physics 'hydra.run.dir=$(S2R)/cv/compare'

# The data-size curve: the same cross-validation, training on 10 / 25 / 50 % of each fold's
# training flights; one table per fraction with the ratios to physics (`make data-size-0.25`:
# one fraction), then the curve: one table of every model and fraction, the 100 % point from
# `make sim2real-cv` (names <model>_<fraction>, e.g. tvae_0_25).
FRACTIONS ?= 0.1 0.25 0.5
data-size: $(addprefix data-size-,$(FRACTIONS))
	$(BIN)/tvae-compare $(foreach f,$(FRACTIONS),$(call RESULTS,size_$(f),,_$(subst .,_,$(f)))) \
	  $(call RESULTS,cv,,_1) 'hydra.run.dir=$(S2R)/size/compare'
data-size-%: $(STAMP)
	$(call CV,size_$*,tvae_sim2real,experiment=sim2real data.train_fraction=$*)
	$(call CV,size_$*,tvae,experiment=real_mpi model=tvae data.train_fraction=$*)
	$(call CV,size_$*,physics,experiment=real_mpi model=physics data.train_fraction=$*)
	$(BIN)/tvae-compare $(call RESULTS,size_$*) reference=physics \
	  'hydra.run.dir=$(S2R)/size_$*/compare'

# the newest `make train` checkpoint, where there is one: a TVAE's timing depends on its weights
# (bench/latency.py's docstring); without one the benches build random-weight models
TRAINED  = $(lastword $(sort $(wildcard outputs/train/*/checkpoints/best.ckpt)))

bench: $(STAMP)
	$(BIN)/python bench/latency.py $(if $(TRAINED),--ckpt $(TRAINED)) $(ARGS)
	$(BIN)/python bench/serve_roundtrip.py $(if $(TRAINED),--ckpt $(TRAINED))

# the lean MLflow server on paths.mlflow_uri; prints each experiment's runs and chart URLs, e.g.
#   make ui ARGS="--port 5001"
ui: $(STAMP)
	$(BIN)/python -m tvae.ui $(ARGS)

clean:
	rm -rf outputs multirun .pytest_cache .ruff_cache
