# Two commands on a fresh machine: `make demo` and `make test` (each creates .venv and installs what it needs).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# A machine that sets PYTHONDONTWRITEBYTECODE=1 (this workplace's do) never keeps the bytecode of the packages
# installed below, so every Python process compiles torch, sympy and timm from source again: importing torch, the
# kit and mujoco took 23.4 s against 7.6 s from bytecode on the 2-core VM, paid by each test's subprocess and
# spawned worker. The recipes write it on first import instead (once, for what is imported).
unexport PYTHONDONTWRITEBYTECODE

.PHONY: demo test lint bench setup render-check clean

setup: $(STAMP) render-check

# Reinstall only when the project's dependencies change.
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile -e '.[dev,onnx,xarm,lerobot]'  # bytecode: on first import (above)
	@touch $(STAMP)

# Headless MuJoCo rendering: EGL when an NVIDIA GPU is present, OSMesa otherwise (installed here when missing).
render-check: $(STAMP)
	@bash scripts/ensure_render.sh $(BIN)/python

# The kit's main job, small: calibrate the mock's camera, record scripted demonstrations on the mock xArm6 (standard
# and varied), pretrain an encoder on the standard ones (no weights can be fetched here), train a small FAME teacher
# on the cell's twin through the three phases on that frozen encoder, distil it into a ResNet-18 student, fine-tune
# the student's head on the demos, export it to ONNX (parity-checked), let it drive the mock, and print the success,
# the latency table and where every output is. Demo-sized: about 13 min of compute on a 2-core VM, where the student
# solved 1 of 10 episodes (README: make demo); the methods are compared by benchmarks/table2.py.
D := demo_out
REC := $(BIN)/fame-teleop record --robot mock --expert scripted --size 64x48
ENC := $(D)/encoder/encoder.safetensors
demo: setup
	rm -rf $(D)
	@echo "== 1/7 calibrate the mock's camera (board, intrinsics, hand-eye, drift check)"
	$(BIN)/fame-calib board --out $(D)/calib/board.pdf
	$(BIN)/fame-calib intrinsics --camera mock --out $(D)/calib/camera.json --preview $(D)/calib/view.png
	$(BIN)/fame-calib handeye --robot mock --intrinsics $(D)/calib/camera.json --out $(D)/calib/calibration.json
	$(BIN)/fame-calib check --calibration $(D)/calib/calibration.json
	@echo "== 2/7 demonstrations on the mock (the scripted expert stands in for the keyboard)"
	$(REC) --episodes 40 --seed 2000 --out $(D)/demos/standard --calibration $(D)/calib/calibration.json
	$(REC) --episodes 3 --seed 2100 --vary camera_pose --out $(D)/demos/camera_pose
	$(REC) --episodes 3 --seed 2200 --vary table_texture --out $(D)/demos/table_texture
	$(BIN)/fame-teleop info $(D)/demos/standard --sheets
	@echo "== 3/7 an encoder pretrained on the standard demos (the kit's own, where no weights can be fetched)"
	$(BIN)/fame-train pretrain-encoder --data $(D)/demos/standard --out $(D)/encoder --objective state \
		--image-size 48 64 --epochs 8
	@echo "== 4/7 a FAME teacher on the cell's twin, on that frozen encoder: D0, D1-D3, Dmulti, warm-up, adapters, gate"
	$(BIN)/fame-teleop twin --out $(D)/twin --episodes 5 --size 64x48 --encoder resnet18 --group-norm \
		--weights $(ENC) --image-size 48 64 --down-dims 32 64 128 --epochs-warmup 40 --epochs-adapter 5 \
		--epochs-moe 40 --batch-size 256 --lr 1e-3 --contexts standard --eval-id 2 --eval-ood 0 --eval-max-seconds 20
	$(BIN)/fame-train report $(D)/twin
	@echo "== 5/7 distil the teacher into a ResNet-18 student, fine-tune its head on the demos, export it to ONNX"
	$(BIN)/fame-distill distill --teacher $(D)/twin/moe --out $(D)/student --weights $(ENC) --image-size 48 64 \
		--data $(D)/twin/data/D0 $(D)/twin/data/Dmulti $(D)/demos/standard $(D)/demos/camera_pose \
		$(D)/demos/table_texture --epochs 2 --batch-size 64
	$(BIN)/fame-distill finetune --student $(D)/student --out $(D)/student_tuned --freeze-encoder --epochs 60 \
		--batch-size 256 --lr 1e-3 --data $(D)/demos/standard $(D)/demos/camera_pose $(D)/demos/table_texture
	$(BIN)/fame-distill export --policy $(D)/student_tuned
	@echo "== 6/7 the exported student drives the mock (simulated clock), then the scripted expert through the same"
	@echo "   runner with 200 ms charged per chunk: the runner's ceiling (its success means runner and task work)"
	$(BIN)/fame-deploy run --robot mock --clock sim --policy $(D)/student_tuned --runtime onnx --episodes 10 \
		--max-seconds 20 --size 64 48 --action-horizon 4 --record $(D)/run --keys none
	$(BIN)/fame-deploy run --robot mock --clock sim --policy expert:scripted --episodes 3 --sim-latency 200 \
		--max-seconds 30 --size 160 120 --record $(D)/run_expert --keys none
	@echo "== 7/7 latency per chunk, teacher and student, PyTorch and ONNX Runtime"
	$(BIN)/fame-distill latency --policy $(D)/twin/moe $(D)/student_tuned --repeats 10
	@echo ""
	@echo "outputs: $(D)/calib/ (board PDF, intrinsics, calibration.json, the check's overlay), $(D)/demos/ (episodes,"
	@echo "  contact_sheets/), $(D)/encoder/ (the pretrained encoder and its provenance), $(D)/twin/ (the teacher:"
	@echo "  data/ D0..Dmulti, warmup/ adapters/ moe/, eval/, report/ gate heatmaps and t-SNE), $(D)/student/ (distilled,"
	@echo "  report/), $(D)/student_tuned/ (fine-tuned, ONNX beside it), $(D)/run/ (the student's episodes on the mock:"
	@echo "  open them in Foxglove or fame-teleop info). Demo-sized: a success rate over 10 episodes says little about the"
	@echo "  method; benchmarks/table2.py compares the methods."

# The suite in two parts: most of it on TEST_WORKERS pytest-xdist workers of one thread each (a file per worker at a
# time, so a module's fixtures are built once), then the wall-clock tests (marked `serial`) alone, since a recorder
# or a controller simulator sharing the cores with a training test falls behind its rate.
TEST_WORKERS ?= 2
test: setup
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile -m "not serial"
	$(BIN)/python -m pytest -m serial

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: setup
	$(BIN)/python benchmarks/train_throughput.py

clean:
	rm -rf demo_out .pytest_cache .ruff_cache
