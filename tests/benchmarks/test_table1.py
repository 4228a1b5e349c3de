"""benchmarks/table1.py on tiny settings: the steps and their order, the encoder in every role, the seeds, the paired
table and caption, an interrupted run continuing; and Meta-World's state through the run's own pretraining."""

import inspect
import json
import sys
from dataclasses import asdict, replace
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import pretrain as recipe_module
import table1

import fame.evaluate
import fame.pretrain
from fame.checkpoint import CONFIG_FILE, FORMAT, read_config
from fame.data.dataset import EpisodeArrays
from fame.errors import ConfigError, FameError
from fame.evaluate import EpisodeResult, EvalConfig
from fame.models.encoders import build_encoder
from fame.pipeline import CURVE_SEED
from fame.sim.metaworld import STATE_SOURCE

HP, DC = "handle-pull-v3", "drawer-close-v3"


def recorder(real, calls):
    """A stand-in for `real` that records each call's arguments by name (defaults filled in), refusing a call that
    `real` itself would refuse (a wrong keyword, a missing argument)."""
    signature = inspect.signature(real)

    def fake(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        calls.append(bound.arguments)

    return fake


def checkpoint(folder: Path, config) -> Path:
    """A checkpoint directory holding only its config (what the table and the evaluation's first check read)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CONFIG_FILE).write_text(json.dumps({"format": FORMAT, "policy": config.to_dict()}))
    return folder


def made_up_episodes(monkeypatch, outcome):
    """fame.evaluate.evaluate on made-up episodes: outcome(checkpoint, env, episode) -> success; each episode's factor
    values are a function of its draw (env, episode) only, as the real seeded draws are."""
    monkeypatch.setattr(fame.evaluate, "load_policy", lambda path, **kw: SimpleNamespace(config=read_config(path)))

    def episodes(path, cfg, jobs):
        return [EpisodeResult(env, e, outcome(path, env, e), 9, {"lighting": {"scale": int(env) + e}})
                for env, _, _, e in jobs]  # fmt: skip

    monkeypatch.setattr(fame.evaluate, "_evaluate_inline", episodes)


def test_the_quick_protocol_pretrains_per_task_then_evaluates_each_method_after_its_training(tmp_path):
    run = table1.Table1(tmp_path / "t1", table1.QUICK, "cpu")
    per_task = ["pretraining data", "pretrain encoder", "seed0 datasets", "seed0 FAME", "seed0 eval FAME",
                "seed0 DINO-DP", "seed0 eval DINO-DP", "seed0 ResNet-DP", "seed0 eval ResNet-DP"]  # fmt: skip
    assert [name for name, _ in run.steps()] == [f"{t} {s}" for t in (HP, DC) for s in per_task]
    # A given file replaces the pretraining, in every role of every task.
    given = table1.Table1(tmp_path / "t2", replace(table1.QUICK, weights="enc.safetensors"), "cpu")
    assert [n for n, _ in given.steps()][:2] == [f"{HP} seed0 datasets", f"{HP} seed0 FAME"]
    assert given.weights(HP) == given.weights(DC) == "enc.safetensors"
    # The paper's protocol: nine tasks, three seeds, five methods, no pretraining of the kit's.
    full = table1.Table1(tmp_path / "t3", table1.FULL)
    names = [n for n, _ in full.steps()]
    assert len(names) == 9 * 3 * (1 + 2 * 5) and not any("pretrain" in n for n in names)
    assert names[:3] == ["coffee-pull-v3 seed0 datasets", "coffee-pull-v3 seed0 FAME", "coffee-pull-v3 seed0 eval FAME"]
    assert names[-2:] == ["peg-insert-side-v3 seed2 ResNet-DP", "peg-insert-side-v3 seed2 eval ResNet-DP"]


def test_every_role_starts_from_its_tasks_own_pretrained_encoder(tmp_path, monkeypatch):
    phases, baselines = [], []
    monkeypatch.setattr(table1, "run_phases", recorder(table1.run_phases, phases))
    monkeypatch.setattr(table1, "run_baseline", recorder(table1.run_baseline, baselines))
    run = table1.Table1(tmp_path / "t1", table1.QUICK, "cpu")
    for method in ("FAME", "DINO-DP", "ResNet-DP"):
        run.train(method, HP, 0)
    run.train("DINO-DP", DC, 0)
    mine = str(tmp_path / "t1" / HP / "encoder" / "encoder.safetensors")
    chain, (dino, resnet, other) = phases[0], baselines
    for call in (chain, dino, resnet):
        c = call["policy_cfg"]
        assert (c.encoder, c.encoder_weights, c.group_norm, c.image_size, c.camera) == (
            "resnet18", mine, True, (48, 64), "corner")  # fmt: skip
    assert other["policy_cfg"].encoder_weights == str(tmp_path / "t1" / DC / "encoder" / "encoder.safetensors")
    # FAME's chain and DINO-DP: the frozen encoder, heads on cached features at their batch and rate.
    assert chain["out"] == run.run_dir(HP, 0) and list(chain["factors"]) == list(table1.FACTOR_NAMES)
    assert (chain["phases"].epochs_warmup, chain["phases"].epochs_adapter, chain["phases"].epochs_moe) == (100, 20, 100)
    for call in (chain, dino):
        assert not call["policy_cfg"].train_encoder and call["policy_cfg"].crop == 1.0
        assert (call["cfg"].batch_size, call["cfg"].lr) == (256, 1e-3)
    assert dino["cfg"].epochs == table1.QUICK.frozen_epochs and dino["encoder_lr_scale"] == 1.0
    # The baselines learn from the seven datasets FAME's phases used.
    assert [Path(d).name for d in dino["data"]] == ["D0", "D1", "D2", "D3", "D4", "D5", "Dmulti"]
    assert all(Path(d).parent == run.run_dir(HP, 0) / "data" for d in dino["data"])
    # ResNet-DP end to end as benchmarks/pretrain.py's --e2e recipe: DP's crop, the encoder at a tenth of the head.
    q, r = table1.QUICK, recipe_module.Protocol()
    assert (q.e2e_crop, q.e2e_batch_size, q.e2e_lr, q.e2e_encoder_lr_scale) == (
        r.e2e_crop, r.e2e_batch, r.e2e_lr, r.e2e_encoder_lr_scale)  # fmt: skip
    assert resnet["policy_cfg"].train_encoder and resnet["policy_cfg"].crop == 0.875
    assert (resnet["cfg"].epochs, resnet["cfg"].batch_size, resnet["cfg"].lr) == (q.e2e_epochs, 64, 1e-3)
    assert resnet["encoder_lr_scale"] == 0.1
    assert "ResNet-DP 3 end to end (batch 64, random crop 0.875, head lr 0.001, encoder 0.0001)" in q.settings()
    # The paper's protocol: a frozen hub ResNet (R3M) keeps its BatchNorm, ResNet-DP trains with GroupNorm.
    full = table1.Table1(tmp_path / "t2", table1.FULL)
    baselines.clear()
    full.train("R3M-DP", HP, 1)
    full.train("ResNet-DP", HP, 1)
    r3m, e2e = baselines
    assert (r3m["policy_cfg"].encoder, r3m["policy_cfg"].group_norm, r3m["cfg"].seed) == ("r3m_resnet18", False, 1)
    assert e2e["policy_cfg"].group_norm and e2e["policy_cfg"].encoder_weights == "auto"
    assert (e2e["cfg"].lr, e2e["encoder_lr_scale"]) == (1e-4, 1.0)  # Diffusion Policy's one rate
    # A ResNet-18 file cannot stand in for DINOv2: refused before any step.
    with pytest.raises(ConfigError, match="dinov2_vits14"):
        table1.Table1(tmp_path / "t3", replace(table1.FULL, weights="enc.safetensors")).check()
    with pytest.raises(ConfigError, match="unknown Meta-World task"):
        table1.Table1(tmp_path / "t4", replace(table1.QUICK, tasks=("handle-pul-v3",))).check()


def test_the_pretraining_data_have_a_seed_of_their_own_and_every_method_meets_the_same_draws(tmp_path, monkeypatch):
    collected, pretrained = [], []
    monkeypatch.setattr(table1, "collect", recorder(table1.collect, collected))
    monkeypatch.setattr(fame.pretrain, "pretrain_encoder", recorder(fame.pretrain.pretrain_encoder, pretrained))
    run = table1.Table1(tmp_path / "t1", replace(table1.QUICK, seeds=2), "cpu")
    run.pretraining_data(HP)
    run.pretrain(HP)
    run.datasets(HP, 1)
    first, *chain = collected
    assert (first["task"], first["dataset"], first["seed"]) == (HP, "D0", recipe_module.PRETRAIN_SEED)
    assert first["episodes"] == table1.QUICK.pretrain_episodes
    assert first["out"] == tmp_path / "t1" / HP / "pretrain_data"
    # Neither a demonstration seed (the run's seeds, up to the full protocol's three) nor an evaluation's.
    assert recipe_module.PRETRAIN_SEED not in {*range(table1.FULL.seeds), EvalConfig().seed, CURVE_SEED}
    assert [c["dataset"] for c in chain] == ["D0", "D1", "D2", "D3", "D4", "D5", "Dmulti"]
    assert {c["seed"] for c in chain} == {1} and all(c["out"].parent == run.run_dir(HP, 1) / "data" for c in chain)
    assert {(c["image_size"], c["camera"]) for c in collected} == {((48, 64), "corner")}
    (call,) = pretrained
    assert call["data"] == first["out"] and Path(run.weights(HP)).parent == call["out"]
    cfg = call["cfg"]
    assert cfg.objective == "state" and cfg.image_size == (48, 64) and cfg.train.epochs == 20
    r = recipe_module.Protocol()
    assert (cfg.train.batch_size, cfg.train.lr) == (r.pretrain_batch, r.pretrain_lr)
    # The evaluation: the five test environments, evaluation ranges, one seed for every method and seed.
    e = run.eval_cfg(DC)
    assert (e.task, e.envs, e.split, e.seed, e.episodes) == (DC, (1, 2, 3, 4, 5), "eval", EvalConfig().seed, 8)


def test_the_paired_table_puts_every_method_against_fame_on_the_same_draws(tmp_path, monkeypatch):
    outcomes = {"fame": lambda env, e: e < 3, "dino": lambda env, e: e == 0 and env == "1"}  # 3/4 against 1/4 in env 1
    made_up_episodes(monkeypatch, lambda path, env, e: outcomes[Path(path).name](env, e))
    cfg = EvalConfig(task=HP, episodes=4, workers=1, progress=False)
    policy = table1.Table1(tmp_path / "t1", table1.QUICK).policy(HP, "resnet18")
    fame_eval = fame.evaluate.evaluate(checkpoint(tmp_path / "fame", policy), cfg)
    dino_eval = fame.evaluate.evaluate(checkpoint(tmp_path / "dino", policy), cfg)
    comparison = table1.paired({"DINO-DP": [dino_eval], "FAME": [fame_eval]})
    assert [p["name"] for p in comparison["policies"]] == ["FAME", "DINO-DP"]
    env1 = comparison["cells"]["1"]
    assert [p["successes"] for p in env1["policies"]] == [3, 1] and env1["differences"][0]["difference"] == -0.5
    assert comparison["average"]["episodes"] == 20  # five environments, four episodes each
    assert comparison["average"]["differences"][0]["difference"] == pytest.approx((1 - 15) / 20)
    lo, hi = comparison["average"]["differences"][0]["ci95"]
    assert -1 <= lo < -0.7 < hi < 0  # FAME's 15/20 against DINO-DP's 1/20: clearly apart
    per_env = table1.summary([fame_eval])["per_env"]
    text = table1.paired_table(comparison, per_env)
    assert "| 2 (object_size + object_colour) | 75 (3/4, 30-95) | 0 (0/4, 0-49) | -75 (" in text
    assert "| average | 75 (15/20, 53-89) | 5 (1/20, 1-24) |" in text
    # An episode that met other factor values is no pair.
    other = json.loads(json.dumps(dino_eval))
    other["episodes"][0]["factors"] = {"lighting": {"scale": 99}}
    with pytest.raises(FameError, match="another draw"):
        table1.paired({"FAME": [fame_eval], "DINO-DP": [other]})


def test_an_interrupted_run_continues_from_its_finished_steps_to_table_one(tmp_path, monkeypatch, capsys):
    tiny = replace(table1.QUICK, name="tiny", eval_episodes=2)
    out = tmp_path / "table1"
    trained = []

    def train(self, method, task, seed):
        if (method, task) == ("DINO-DP", DC) and len(trained) == 4:  # the second task's DINO-DP: Ctrl-C
            trained.append("interrupted")
            raise KeyboardInterrupt
        trained.append((method, task))
        source = f"file:{self.weights(task)}#sha256=00ee (kit-pretrained: state)"
        cfg = replace(self.policy(task, self.encoder(method)), encoder_weights_source=source)
        checkpoint(self.run_dir(task, seed) / table1.CHECKPOINTS[method], cfg)

    for step in ("pretraining_data", "pretrain"):
        monkeypatch.setattr(table1.Table1, step, lambda self, task: None)
    monkeypatch.setattr(table1.Table1, "datasets", lambda self, task, seed: None)
    monkeypatch.setattr(table1.Table1, "train", train)
    wins = {"moe": 2, "dino_dp": 1, "resnet_dp": 0}  # episodes 0..k-1 of each environment succeed
    made_up_episodes(monkeypatch, lambda path, env, e: e < wins[Path(path).name])
    with pytest.raises(KeyboardInterrupt):
        table1.Table1(out, tiny, "cpu", workers=1).run()
    done = list(json.loads((out / "timings.json").read_text()))
    assert len(done) == 14 and done[-1] == f"{DC} seed0 eval FAME"  # a whole task, then FAME's row of the next
    capsys.readouterr()
    result = table1.Table1(out, tiny, "cpu", workers=1).run()
    printed = capsys.readouterr().out
    assert all(f"[done] {step} (" in printed for step in done)
    assert trained[5:] == [("DINO-DP", DC), ("ResNet-DP", DC)]  # nothing trained twice
    assert list(json.loads((out / "timings.json").read_text()))[14:] == [
        f"{DC} seed0 {s}" for s in ("DINO-DP", "eval DINO-DP", "ResNet-DP", "eval ResNet-DP")]  # fmt: skip
    fame_row = result["tasks"][HP]["methods"]["FAME"]
    assert (fame_row["average"]["successes"], fame_row["average"]["episodes"], fame_row["mean"]) == (10, 10, 1.0)
    resnet = result["tasks"][DC]["paired"]["average"]["differences"][0]
    assert (resnet["name"], resnet["difference"]) == ("ResNet-DP", -1.0)  # 0/10 against FAME's 10/10
    text = (out / "table1.md").read_text()
    head = "| task | ResNet-DP | ResNet-DP (paper) | DINO-DP | DINO-DP (paper) | FAME | FAME (paper) |"
    assert text.splitlines()[0] == head
    row = "| handle-pull-v3 | 0 (0/10, 0-28) | 12.33 | 50 (5/10, 24-76) | 20.00 | 100 (10/10, 72-100) | 57.00 |"
    assert row in text
    assert "| drawer-close-v3 | 0 (0/10, 0-28) | - |" in text  # not one of the paper's tasks
    for task in (HP, DC):  # each task's own encoder, named once for all its roles
        weights = f"file:{out / task / 'encoder' / 'encoder.safetensors'}#sha256=00ee (kit-pretrained: state)"
        assert f"{task}: every method's encoder (frozen, or the end-to-end start), resnet18: {weights}" in text
    assert "standing in for the paper's DINOv2 ViT-S/14" in text and "tiny protocol" in text and "Machine: " in text
    assert f"## {DC}: per test environment, paired on the same draws" in text and "| DINO-DP − FAME |" in text
    assert json.loads((out / "table1.json").read_text())["paper"] == table1.PAPER
    with pytest.raises(ConfigError, match="other settings"):
        table1.Table1(out, table1.QUICK, "cpu")


def test_the_runs_own_pretraining_learns_from_metaworlds_state(tmp_path):
    tiny = replace(table1.QUICK, tasks=(HP,), image_size=(32, 32), pretrain_episodes=1, pretrain_epochs=1)
    run = table1.Table1(tmp_path / "t1", tiny, "cpu", workers=1)
    run.pretraining_data(HP)
    data = EpisodeArrays.load([tmp_path / "t1" / HP / "pretrain_data"], image_size=(32, 32))
    assert data.state_source == STATE_SOURCE and data.require_state().shape == (data.num_frames, 39)
    run.pretrain(HP)
    record = json.loads((tmp_path / "t1" / HP / "encoder" / "pretrain.json").read_text())["provenance"]
    assert (record["objective"], record["state_source"], record["varied_factors"]) == ("state", STATE_SOURCE, [])
    # The file loads as every role's policy will load it (GroupNorm), and says what it is.
    cfg = run.policy(HP, "resnet18")
    built = build_encoder("resnet18", weights=cfg.encoder_weights, group_norm=cfg.group_norm)
    assert "(kit-pretrained: state, 1 episodes of the standard scene" in built.weights_source


def test_a_run_on_other_tasks_adds_its_rows_to_the_committed_table_and_another_protocol_replaces_it():
    def result(tasks, cpu, **changes):
        protocol = replace(table1.QUICK, tasks=tasks, **changes)
        machine = {"cpu": cpu, "cores": 2, "torch_threads": 2, "gpu": None, "torch": "2.14.1"}
        rows = {t: {"methods": {}, "encoder_weights": {"FAME": f"file:{t}.safetensors"}, "paired": {}} for t in tasks}
        return {"protocol": asdict(protocol), "settings": protocol.settings(), "machine": machine, "tasks": rows,
                "paper": table1.PAPER, "timings_s": {f"{t} pretrain encoder": 1.0 for t in tasks}}  # fmt: skip

    committed = json.loads(json.dumps(result((HP,), "AMD EPYC")))  # as read back from the results file
    merged = table1.merge_tasks(committed, result((DC,), "Intel Xeon"))
    assert list(merged["tasks"]) == merged["protocol"]["tasks"] == [HP, DC]
    assert "2 task(s)" in merged["settings"] and set(merged["timings_s"]) == {f"{HP} pretrain encoder",
                                                                              f"{DC} pretrain encoder"}  # fmt: skip
    assert [merged["tasks"][t]["machine"]["cpu"] for t in (HP, DC)] == ["AMD EPYC", "Intel Xeon"]
    text = table1.caption(merged)
    assert f"Machines: {HP}: AMD EPYC, 2 cores" in text and f"; {DC}: Intel Xeon, 2 cores" in text
    again = table1.merge_tasks(json.loads(json.dumps(merged)), result((DC,), "AMD EPYC"))  # a task rerun: its row
    assert list(again["tasks"]) == [HP, DC] and again["tasks"][DC]["machine"]["cpu"] == "AMD EPYC"
    assert "Machine: AMD EPYC" in table1.caption(again)
    other = result((DC,), "AMD EPYC", eval_episodes=4)  # another protocol: the run's result alone
    assert table1.merge_tasks(committed, other) is other
    assert table1.protocol_differences(committed, other) == ["eval_episodes"]
    older = json.loads(json.dumps(committed))
    older["protocol"]["retired_setting"] = 1  # a key only the committed file has is a difference too
    assert table1.protocol_differences(older, result((DC,), "AMD EPYC")) == ["retired_setting"]
    assert table1.merge_tasks(None, other) is other
