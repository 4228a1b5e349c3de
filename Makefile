# Two commands on a fresh machine: `make demo` and `make test` (each creates .venv and installs what it needs).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test lint bench setup render-check clean

setup: $(STAMP) render-check

# Reinstall only when the project's dependencies change.
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile -e '.[dev,onnx,xarm]'  # bytecode is compiled on first import
	@touch $(STAMP)

# Headless MuJoCo rendering: EGL when an NVIDIA GPU is present, OSMesa otherwise (installed here when missing).
render-check: $(STAMP)
	@bash scripts/ensure_render.sh $(BIN)/python

# The longest path the kit has: the mock camera calibrated (board, intrinsics, hand-eye, drift check), scripted
# demonstrations on the mock xArm6 carrying that calibration (standard and with camera-pose variation),
# their table and contact sheets, a replay through the control loop, then the FAME chain on synthetic data and on
# Meta-World (tiny settings; random encoder weights on an offline machine, so the numbers show the plumbing only).
DEMOS := demo_out/demos
demo: setup
	rm -rf $(DEMOS) demo_out/metaworld demo_out/student demo_out/student_tuned demo_out/run demo_out/latency \
		demo_out/calib
	$(BIN)/fame-calib board --out demo_out/calib/board.pdf
	$(BIN)/fame-calib intrinsics --camera mock --out demo_out/calib/camera.json --preview demo_out/calib/view.png
	$(BIN)/fame-calib handeye --robot mock --intrinsics demo_out/calib/camera.json \
		--out demo_out/calib/calibration.json
	$(BIN)/fame-calib check --calibration demo_out/calib/calibration.json
	$(BIN)/fame-teleop record --robot mock --expert scripted --episodes 3 --size 160x120 --out $(DEMOS)/standard \
		--calibration demo_out/calib/calibration.json
	$(BIN)/fame-teleop record --robot mock --expert scripted --episodes 2 --size 160x120 --vary camera_pose \
		--out $(DEMOS)/camera_pose
	$(BIN)/fame-teleop info $(DEMOS)/standard --sheets
	$(BIN)/fame-teleop info $(DEMOS)/camera_pose --sheets
	$(BIN)/fame-teleop replay $(DEMOS)/standard/episode_0000.mcap
	$(BIN)/fame-train demo --out demo_out
	$(BIN)/fame-train all --task handle-pull-v3 --out demo_out/metaworld --episodes 2 --eval-episodes 1 \
		--eval-max-steps 100 --epochs 2 --batch-size 32 --encoder resnet18 --weights none --image-size 56 56 \
		--down-dims 32 64
	$(BIN)/fame-distill distill --teacher demo_out/metaworld/moe --out demo_out/student --weights none \
		--data demo_out/metaworld/data/D0 demo_out/metaworld/data/Dmulti $(DEMOS)/standard $(DEMOS)/camera_pose \
		--epochs 3 --batch-size 32
	$(BIN)/fame-distill finetune --student demo_out/student --data $(DEMOS)/standard $(DEMOS)/camera_pose \
		--out demo_out/student_tuned --epochs 5 --batch-size 16
	$(BIN)/fame-distill export --policy demo_out/student_tuned
	$(BIN)/fame-distill latency --policy demo_out/metaworld/moe demo_out/student_tuned
	$(BIN)/fame-deploy run --robot mock --policy demo_out/student_tuned --runtime onnx --max-seconds 15 \
		--record demo_out/run --keys none
	$(BIN)/python benchmarks/latency.py --quick --repeats 20 --seconds 4 --out demo_out/latency
	@echo "demo outputs: demo_out/calib/ (the board PDF, the mock camera's intrinsics, its hand-eye calibration and"
	@echo "  the check's overlay picture), $(DEMOS)/ (episodes and contact_sheets/), demo_out/ (synthetic FAME run: report.json,"
	@echo "  pictures), demo_out/metaworld/ (Meta-World chain: data, checkpoints, eval.md), demo_out/student/ (the"
	@echo "  distilled ResNet-18 student, report/), demo_out/student_tuned/ (fine-tuned on the demos, ONNX export),"
	@echo "  demo_out/run/ (the exported student driving the mock, logged), demo_out/latency/ (stage latency table)."
	@echo "  Tiny settings and random encoder weights: the numbers show the plumbing, not the method."

test: setup
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: setup
	$(BIN)/python benchmarks/train_throughput.py

clean:
	rm -rf demo_out .pytest_cache .ruff_cache
