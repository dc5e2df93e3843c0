# Thin wrappers over `python -m psi0_jax...`. Pick a registry entry with CONFIG=, override any
# field with ARGS= (e.g. make pretrain CONFIG=debug ARGS="--num-steps 50 --overwrite").
VENV   ?= .venv
PY     := $(VENV)/bin/python
CONFIG ?=
ARGS   ?=
CKPT   ?=
STAMP  := $(VENV)/.installed-stamp
config_flag = $(if $(CONFIG),--config $(CONFIG),)

.PHONY: install test test-all parity demo demos pretrain pretrain-vlm features posttrain finetune rl rl-sweep eval-rl sim2sim eval serve bench lint lerobot-check clean

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,serve]'
	# openpi's client, which the server's tests drive it with, declares numpy<2 but runs on 2.
	$(PY) -m pip install -q --no-deps -c constraints.txt openpi-client
	touch $(STAMP)

install: $(STAMP)

# Fast suite (slow tests deselected); a test file runs on one worker, so its module fixtures compile
# once, and files sharing a costly session fixture run together (tests/scheduling.py).
test: install
	$(PY) -m pytest -m "not slow" -n 2 --dist loadfile --no-loadscope-reorder -q --durations=25 $(ARGS)

test-all: install
	$(PY) -m pytest -n 2 --dist loadfile --no-loadscope-reorder -q --durations=25 $(ARGS)

# The Qwen3-VL port against transformers: a virtualenv of its own (CPU torch, pinned transformers;
# never the project's) rewrites tests/system2/fixtures/qwen3_vl_tiny, then our loader and forward
# pass are compared with it. Seeded: a rebuild differs from the committed fixture by float rounding.
PARITY_VENV ?= .venv-parity
PARITY_PINS := torch==2.13.0+cpu transformers==5.23.0 safetensors==0.8.0 tokenizers==0.23.3 pillow==13.0.0 numpy==2.4.6
parity: install
	test -x $(PARITY_VENV)/bin/python || python3 -m venv $(PARITY_VENV)
	$(PARITY_VENV)/bin/python -m pip install -q $(PARITY_PINS)
	$(PARITY_VENV)/bin/python experiments/qwen3_vl_parity.py --out tests/system2/fixtures/qwen3_vl_tiny
	$(PY) -m pytest -q -p no:cacheprovider tests/system2/test_qwen3_vl_parity.py

# Every stage at CPU scale (ARGS="--stages pretrain" for one; see python -m psi0_jax.pipeline.demo -h).
demo: install
	$(PY) -m psi0_jax.pipeline.demo $(ARGS)

# Scripted-expert demonstrations recorded in MJX, written as a LeRobot dataset (TASK=reach|debug).
TASK ?= debug
demos: install
	$(PY) -m psi0_jax.pipeline.record_demos --task $(TASK) $(ARGS)

pretrain: install
	$(PY) -m psi0_jax.system1.pretrain $(config_flag) $(ARGS)

# Psi-0 stage 1 (System-2): Qwen3-VL on FAST action tokens; CONFIG=debug|demo (EgoDex format),
# CONFIG=lerobot_debug (make demos ARGS="--camera --camera-size 64x64": g1_36 and the head camera)
pretrain-vlm: install
	$(PY) -m psi0_jax.system2.pretrain_vlm $(config_flag) $(ARGS)

# System-2 features of every frame of a dataset, stored beside it for --data.feature-cache, e.g.
# make features DATA=runs/demos/debug ARGS="--system2.image-height 32 --system2.image-width 32"
# (points3d, on demos recorded with --camera --depth: ARGS="--system2.source points3d ...")
features: install
	$(if $(DATA),,$(error DATA=<dataset root> is required))
	$(PY) -m psi0_jax.system2.feature_cache --data.path $(DATA) $(ARGS)

# Joint-space stages (default configs posttrain_g1 / finetune_g1; CONFIG=posttrain_debug and
# finetune_debug chain from `make pretrain CONFIG=debug` on CPU). ARGS="--init-from ''": scratch.
posttrain: install
	$(PY) -m psi0_jax.system1.posttrain $(config_flag) $(ARGS)

finetune: install
	$(PY) -m psi0_jax.system1.finetune $(config_flag) $(ARGS)

# System-0 PPO (CONFIG=debug: the G1 at tiny scale on CPU; point_mass; g1_locomotion on a GPU).
rl: install
	$(PY) -m psi0_jax.system0.train $(config_flag) $(ARGS)

# A grid of PPO hyperparameters x seeds as one vmapped program (CONFIG=point_mass|debug), e.g.
# make rl-sweep CONFIG=point_mass ARGS="--learning-rate 1e-3 3e-3 --entropy-coef 0 1e-2 --seeds 3"
rl-sweep: install
	$(PY) -m psi0_jax.system0.sweep $(config_flag) $(ARGS)

# Evaluate a System-0 run (default runs/rl/<CONFIG>; ARGS="--run-dir DIR" for another).
eval-rl: install
	$(PY) -m psi0_jax.system0.evaluate $(config_flag) $(ARGS)

# A System-0 policy in plain MuJoCo (mj_step) through a fixed command schedule, e.g.
# make sim2sim POLICY=runs/rl/g1_locomotion
sim2sim: install
	$(PY) -m psi0_jax.system0.sim2sim --policy $(POLICY) $(ARGS)

# Closed-loop eval of System-1 (+ System-0 with ARGS="--system0 DIR") on a reach task, e.g.
# make eval CKPT=runs/posttrain_debug ARGS="--task debug --episodes 16"; a delay sweep of every
# executor on the same episodes: ARGS="--task reach_moving --delays 0,33,66,100,160,200,300".
eval: install
	$(if $(CKPT),,$(error CKPT=<System-1 run dir> is required))
	$(PY) -m psi0_jax.pipeline.evaluate --system1 $(CKPT) $(ARGS)

# Serve System-2 + System-1 over a websocket in openpi's wire format (psi0_jax/pipeline/serve.py),
# e.g. make serve CKPT=runs/finetune_g1 ARGS="--host 0.0.0.0 --port 8000 --guidance".
serve: install
	$(if $(CKPT),,$(error CKPT=<System-1 run dir> is required))
	$(PY) -m psi0_jax.pipeline.serve --checkpoint $(CKPT) $(ARGS)

bench: install
	$(PY) -m psi0_jax.bench $(ARGS)

lint: install
	$(PY) -m ruff check psi0_jax tests experiments

# Our datasets against the lerobot package itself (slow, optional): its loader, episode deletion
# and merging with a dataset it records (tests/data/test_lerobot_package.py). LeRobot needs torch,
# so it gets a venv of its own with the CPU wheel; lerobot 0.4.4 pins torch<2.11, hence --no-deps
# and the dataset modules' own imports pinned here. torchvision and torchcodec: the builds for torch
# 2.13 (torchcodec 0.13 is the last CPU-only wheel); torchcodec finds FFmpeg through ffmpeg-libs,
# links to the copy PyAV bundles.
LEROBOT_VENV  := .venv-lerobot
LEROBOT_PY    := $(LEROBOT_VENV)/bin/python
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed-stamp
LEROBOT_TORCH := torch==2.13.0+cpu
LEROBOT_DEPS  := datasets==4.8.5 huggingface-hub==0.35.3 av==15.1.0 jsonlines==4.0.0 \
	accelerate==1.16.0 packaging==25.0 pillow==13.0.0
FFMPEG_LIBS   := avutil avcodec avformat avdevice avfilter swscale swresample

$(LEROBOT_STAMP): Makefile
	python3 -m venv $(LEROBOT_VENV)
	$(LEROBOT_PY) -m pip install -q --upgrade pip
	$(LEROBOT_PY) -m pip install -q $(LEROBOT_TORCH)
	$(LEROBOT_PY) -m pip install -q --no-deps lerobot==0.4.4 torchvision==0.28.0 torchcodec==0.13.0
	$(LEROBOT_PY) -m pip install -q $(LEROBOT_TORCH) $(LEROBOT_DEPS)
	libs=$$($(LEROBOT_PY) -c 'import av, os; print(os.path.join(os.path.dirname(av.__file__), os.pardir, "av.libs"))') && \
	rm -rf $(LEROBOT_VENV)/ffmpeg-libs && mkdir $(LEROBOT_VENV)/ffmpeg-libs && \
	for f in "$$libs"/*.so*; do ln -s "$$(realpath "$$f")" $(LEROBOT_VENV)/ffmpeg-libs/; done && \
	for lib in $(FFMPEG_LIBS); do \
	  f=$$(realpath "$$libs"/lib$$lib-*.so.*); \
	  ln -s "$$f" $(LEROBOT_VENV)/ffmpeg-libs/lib$$lib.so.$$(basename "$$f" | sed -E 's/.*[.]so[.]([0-9]+).*/\1/'); \
	done
	$(LEROBOT_PY) -c 'import torch; assert torch.__version__ == "2.13.0+cpu", torch.__version__'
	touch $(LEROBOT_STAMP)

lerobot-check: install $(LEROBOT_STAMP)
	LEROBOT_CHECK=1 LEROBOT_PYTHON=$(abspath $(LEROBOT_PY)) $(PY) -m pytest -q -p no:cacheprovider \
	  tests/data/test_lerobot_package.py $(ARGS)

clean:
	rm -rf runs .pytest_cache
