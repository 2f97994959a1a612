"""Training stages on a tiny synthetic benchmark: transfer, freezing, resume, evaluate, predict."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from rmp.cli import main
from rmp.data.loader import ScenarioDataset
from rmp.scenario import to_source_frame
from rmp.training.checkpoints import CheckpointError, freeze, load_module, read_checkpoint
from rmp.training.commands import build_module, datamodule, fit
from rmp.training.config import load_config, to_dict

TINY = [
    "model.hidden_dim=32", "model.num_heads=4", "model.feedforward_dim=64", "model.dropout=0.0",
    "data.max_agents=6", "data.max_polylines=16", "data.batch_size=16", "data.eval_batch_size=32", "data.workers=0",
    "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false", "trainer.log_every_n_steps=1",
    "optim.milestones=[1]",
]


def tiny(root, run_dir, *extra):
    return TINY + [f"data.root={root}", f"run_dir={run_dir}"] + list(extra)


@pytest.fixture(scope="module")
def pretrained(synthetic_root, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "pretrain"
    config = load_config(["sumo/autobot_joint/pretrain.yaml"], tiny(synthetic_root, run, "trainer.max_epochs=1"))
    return fit(config)


def test_config_overrides_and_bad_keys():
    config = load_config(["sumo/autobot_joint/pretrain.yaml"], ["mask.ratio=0.5", "trainer.max_epochs=3"])
    assert config.mask.ratio == 0.5 and config.trainer.max_epochs == 3 and config.model.name == "autobot_joint"
    with pytest.raises(ValueError, match="unknown keys in 'mask'"):
        load_config([], ["mask.rato=0.5"])
    with pytest.raises(ValueError, match="task mask"):
        load_config([], ["stage=scratch", "mask.task=pretrain"])


def test_pretrain_run_writes_checkpoints_and_logs(pretrained):
    payload = read_checkpoint(pretrained["last"])  # loads with weights_only=True
    assert payload["hyper_parameters"]["config"]["stage"] == "pretrain"
    run_dir = pretrained["run_dir"]
    from pathlib import Path

    assert (Path(run_dir) / "logs" / "csv" / "version_0" / "metrics.csv").exists() and (Path(run_dir) / "config.yaml").exists()
    assert list((Path(run_dir) / "logs" / "tensorboard").glob("version_0/events.out.tfevents*"))


def test_transfer_copies_encoder_and_frozen_encoder_gets_no_gradient(pretrained, synthetic_root, tmp_path):
    config = to_dict(load_config(["sumo/autobot_joint/finetune.yaml"], tiny(
        synthetic_root, tmp_path / "ft", f"finetune.pretrained={pretrained['best']}", "finetune.freeze_encoder=true")))
    data = datamodule(config)
    module = build_module(config, data)
    source = {k[len("network."):]: v for k, v in read_checkpoint(pretrained["best"])["state_dict"].items()}
    state = module.network.state_dict()
    encoder = [k for k in state if k.startswith(module.network.encoder_prefixes)]
    decoder = [k for k in state if k.startswith("decoder.")]
    assert encoder and decoder
    for name in encoder:
        assert torch.equal(state[name], source[name]), name
    # the task decoder is fresh (paper's wording): some decoder tensor differs from the pretrained one
    assert any(not torch.equal(state[n], source[n]) for n in decoder if state[n].numel() > 1)
    batch = next(iter(data.train_dataloader()))
    module.training_step(batch, 0).backward()
    params = dict(module.network.named_parameters())
    assert all(params[n].grad is None for n in encoder if n in params)
    assert any(params[n].grad is not None and params[n].grad.abs().sum() > 0 for n in decoder if n in params)


def test_encoder_recipe_scales_and_holds_the_pretrained_encoders_learning_rate(pretrained, synthetic_root, tmp_path):
    """``finetune.encoder_lr_scale`` and ``encoder_warmup_steps``: the encoder's groups get lr x scale,
    nothing for the first steps (the fresh decoder trains alone), then the schedule; the decoder's
    groups are untouched."""
    source = {k[len("network."):]: v for k, v in read_checkpoint(pretrained["best"])["state_dict"].items()}

    def finetune(steps: int, name: str):
        config = load_config(["sumo/autobot_joint/finetune.yaml"], tiny(
            synthetic_root, tmp_path / name, f"finetune.pretrained={pretrained['best']}", "finetune.encoder_lr_scale=0.1",
            "finetune.encoder_warmup_steps=3", "optim.warmup_steps=0", f"trainer.max_steps={steps}", "trainer.max_epochs=50"))
        module = build_module(to_dict(config), datamodule(to_dict(config)))
        return config, module

    config, module = finetune(3, "probe")
    groups = module.configure_optimizers()["optimizer"].param_groups
    encoder = [group for group in groups if group["encoder"]]
    task = [group for group in groups if not group["encoder"]]
    # the schedule's base rates (``initial_lr``); at step 0 the encoder's rate is 0, the decoder's its base
    assert encoder and task and [g["initial_lr"] for g in encoder] == pytest.approx([0.1 * config.optim.lr] * len(encoder))
    assert [g["initial_lr"] for g in task] == [config.optim.lr] * len(task)
    assert [g["lr"] for g in encoder] == [0.0] * len(encoder) and [g["lr"] for g in task] == [config.optim.lr] * len(task)
    names = {id(p): n for n, p in module.network.named_parameters()}
    assert all(names[id(p)].startswith(module.network.encoder_prefixes) for g in encoder for p in g["params"])
    assert sum(len(g["params"]) for g in groups) == len(list(module.network.parameters()))

    def trained(steps: int, name: str) -> dict:
        summary = fit(load_config(["sumo/autobot_joint/finetune.yaml"], tiny(
            synthetic_root, tmp_path / name, f"finetune.pretrained={pretrained['best']}", "finetune.encoder_lr_scale=0.1",
            "finetune.encoder_warmup_steps=3", "optim.warmup_steps=0", f"trainer.max_steps={steps}", "trainer.max_epochs=50")))
        return {k[len("network."):]: v for k, v in read_checkpoint(summary["last"])["state_dict"].items()}

    held, after = trained(3, "held"), trained(5, "after")
    prefixes = module.network.encoder_prefixes
    weights = [n for n in held if n.startswith(prefixes) and n in dict(module.network.named_parameters())]
    assert weights and all(torch.equal(held[n], source[n]) for n in weights)  # 3 steps: the encoder waits
    assert any(not torch.equal(held[n], source[n]) for n in held if n.startswith("decoder.") and n in source)
    assert any(not torch.equal(after[n], source[n]) for n in weights)  # then it trains
    with pytest.raises(ValueError, match="encoder_lr_scale must be a number > 0"):
        load_config(["sumo/autobot_joint/finetune.yaml"], ["finetune.encoder_lr_scale=0"])
    with pytest.raises(ValueError, match="optim.schedule=multistep"):
        load_config(["sumo/autobot_joint/finetune.yaml"], ["finetune.encoder_warmup_steps=10", "optim.schedule=multistep"])


def test_init_decoder_copies_everything(pretrained, synthetic_root, tmp_path):
    config = to_dict(load_config(["sumo/autobot_joint/finetune.yaml"], tiny(
        synthetic_root, tmp_path / "ft", f"finetune.pretrained={pretrained['best']}", "finetune.init_decoder=true")))
    module = build_module(config, datamodule(config))
    source = read_checkpoint(pretrained["best"])["state_dict"]
    for name, value in module.network.state_dict().items():
        assert torch.equal(value, source["network." + name]), name


def test_resume_continues_the_same_run(synthetic_root, tmp_path):
    # in fp32: two bf16-mixed runs that agree to 1e-7 in fp32 weights may round apart by a few 1e-6
    fp32 = "trainer.precision=32-true"
    straight = fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, tmp_path / "a", "trainer.max_epochs=2", fp32)))
    first = fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, tmp_path / "b", "trainer.max_epochs=1", fp32)))
    timers = [state for key, state in read_checkpoint(first["last"])["callbacks"].items() if key.startswith("Timer")]
    offset = timers[0]["time_elapsed"]["train"]
    assert 0 < offset <= first["train_seconds"]
    with pytest.raises(FileExistsError, match="--resume"):
        fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, tmp_path / "b", "trainer.max_epochs=2", fp32)))
    resumed = fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, tmp_path / "b", "trainer.max_epochs=2", fp32)), resume=True)
    assert resumed["steps"] == straight["steps"] and resumed["epochs"] == 2
    # the training time counts both starts: the first start's time is in its checkpoint (Lightning's
    # Timer state) and the resumed run counts on from it
    assert offset < resumed["train_seconds"] <= offset + resumed["this_start_seconds"]
    a = read_checkpoint(straight["last"])["state_dict"]
    b = read_checkpoint(resumed["last"])["state_dict"]
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=1e-4, atol=1e-5, msg=name)


def test_a_step_budget_ends_with_a_validation_and_its_checkpoint(synthetic_root, tmp_path):
    # 3 steps, validation every 5 (of the 6 batches of an epoch): without a final validation no
    # checkpoint would be written
    summary = fit(load_config(["sumo/autobot_ego/scratch.yaml"], tiny(
        synthetic_root, tmp_path / "run", "trainer.max_steps=3", "trainer.max_epochs=1000", "trainer.val_check_interval=5",
        "trainer.precision=32-true")))
    assert summary["steps"] == 3
    assert read_checkpoint(summary["last"])["global_step"] == 3


def test_evaluate_and_predict_commands(synthetic_root, tmp_path, capsys):
    run = fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, tmp_path / "s", "trainer.max_epochs=1")))
    from rmp.training.config import resolve_precision

    assert run["precision"] == resolve_precision("auto")  # the config's trainer.precision=auto, resolved for this machine
    out = tmp_path / "metrics.json"
    assert main(["evaluate", run["best"], "--data", str(synthetic_root), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "min_fde" in printed and "num_agents" in printed
    results = json.loads(out.read_text())
    metrics = results["metrics"]
    assert metrics["num_agents"] > 0 and 0 < metrics["min_ade"] < 100 and 0 <= metrics["mr"] <= 1
    assert metrics["min_fde"] <= metrics["brier_min_fde"]
    npz = tmp_path / "pred.npz"
    assert main(["predict", run["best"], "--data", str(synthetic_root), "--out", str(npz)]) == 0
    saved = np.load(npz)
    assert saved["prediction"].shape[:2] == (32, 6) and saved["prediction"].shape[3:] == (30, 2)
    # predictions are in the source frame: undoing the cache's frame gives the scene-frame output
    module = load_module(run["best"]).eval()
    dataset = ScenarioDataset(synthetic_root / "test", 6, 16)
    batch = module._masked(dataset.__getitems__([3]), train=False)
    with torch.no_grad():
        scene, *_ = module.future_outputs(batch, module(batch))
    expected = to_source_frame(scene[0].numpy(), batch["frame"][0].numpy())
    np.testing.assert_allclose(saved["prediction"][3], expected, atol=1e-2)
    np.testing.assert_allclose(saved["probabilities"].sum(axis=1), 1.0, atol=1e-5)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a loadable rmp checkpoint"):
        load_module(bad)


@pytest.mark.slow
def test_two_process_ddp_on_cpu(synthetic_root, tmp_path):
    """Lightning's DDP with the gloo backend on CPU, launched by the rmp command itself."""
    command = [sys.executable, "-m", "rmp.cli", "train"] + tiny(synthetic_root, tmp_path / "ddp", "trainer.max_epochs=1",
                                                              "trainer.devices=2", "trainer.strategy=ddp", "trainer.accelerator=cpu")
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    summary, _ = json.JSONDecoder().raw_decode(result.stdout[result.stdout.index("{"):])
    assert result.stdout.count('"run_dir"') == 1  # only rank 0 reports
    # 96 training scenarios, batch 16, 2 processes: 3 steps each
    assert summary["steps"] == 3


def test_evaluate_occlusion_task_reports_occluded_agents(synthetic_root, tmp_path, capsys):
    import shutil

    from rmp.occlusion import label_cache

    root = tmp_path / "data"
    for split in ("train", "val", "test"):
        shutil.copytree(synthetic_root / split, root / split)
    label_cache(root / "test", seed=0)
    run = fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(root, tmp_path / "s", "trainer.max_epochs=1")))
    out = tmp_path / "occ.json"
    assert main(["evaluate", run["best"], "--data", str(root), "--task", "occlusion", "--agents", "all", "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["task"] == "occlusion"
    occluded, everyone = results["metrics_occluded_agents"], results["metrics_all_agents"]
    assert 0 < occluded["num_agents"] < everyone["num_agents"]
    assert occluded["num_scenarios"] <= everyone["num_scenarios"]
    assert "occluded agents" in capsys.readouterr().out
    # without labels the occlusion task is refused with the command that makes them
    with pytest.raises(ValueError, match="label-occlusion"):
        from rmp.evaluation.evaluate import evaluate_checkpoint

        evaluate_checkpoint(run["best"], synthetic_root, "test", task="occlusion")


def test_hivt_pretrains_transfers_and_evaluates_through_the_same_stages(synthetic_root, tmp_path, capsys):
    """A second backbone runs through the same stages, losses by name and output contract."""
    small = ["model.num_heads=4", "model.num_temporal_layers=1", "model.num_global_layers=1", "model.dropout=0.0",
             "data.max_agents=6", "data.max_polylines=16", "data.batch_size=16", "data.eval_batch_size=32", "data.workers=0",
             "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false", "trainer.max_epochs=1",
             f"data.root={synthetic_root}"]
    pre = fit(load_config(["sumo/hivt64/pretrain.yaml"], small + [f"run_dir={tmp_path / 'p'}"]))
    tuned = fit(load_config(["sumo/hivt64/finetune.yaml"], small + [f"run_dir={tmp_path / 'f'}", f"finetune.pretrained={pre['best']}"]))
    pretrained = read_checkpoint(pre["best"])["state_dict"]
    module = load_module(tuned["best"])
    key = next(k for k in pretrained if k.startswith("network.local_encoder."))
    assert pretrained[key].shape == module.state_dict()[key].shape
    assert main(["evaluate", tuned["best"], "--data", str(synthetic_root), "--out", str(tmp_path / "m.json")]) == 0
    metrics = json.loads((tmp_path / "m.json").read_text())["metrics"]
    assert metrics["num_agents"] > 0 and np.isfinite(metrics["min_fde"])
    # --scene-modes: every scored agent decoded, its modes combined into scene hypotheses, joint metrics
    assert main(["evaluate", tuned["best"], "--data", str(synthetic_root), "--scene-modes", "--out", str(tmp_path / "j.json")]) == 0
    joint = json.loads((tmp_path / "j.json").read_text())
    assert joint["agents"] == "scored" and joint["scene_modes"] == "combined"
    scene, marginal = joint["metrics"], joint["metrics_per_agent"]
    assert scene["num_agents"] == marginal["num_agents"] > metrics["num_agents"] == scene["num_scenarios"]
    assert np.isfinite(scene["joint_min_fde"]) and 0 <= scene["joint_mr"] <= 1 and "joint_min_fde" not in marginal
    assert "scene modes (combined)" in capsys.readouterr().out
    npz = tmp_path / "scene.npz"
    assert main(["predict", tuned["best"], "--data", str(synthetic_root), "--scene-modes", "--out", str(npz)]) == 0
    saved = np.load(npz)
    assert saved["prediction"].shape[1:] == (6, 6, 30, 2) and saved["probabilities"].shape[1:] == (6,)
    np.testing.assert_allclose(saved["probabilities"].sum(axis=1), 1.0, atol=1e-5)
    assert saved["agents"].sum() == scene["num_agents"]  # every scored agent, in one hypothesis set per scene
    from pathlib import Path

    from rmp.evaluation.evaluate import evaluate_checkpoint

    shipped_joint = Path(__file__).parents[2] / "models" / "sumo" / "autobot_joint_motion_scratch_seed0.ckpt"
    with pytest.raises(ValueError, match="scene-level modes already"):
        evaluate_checkpoint(shipped_joint, synthetic_root, "test", scene_modes=True)


def test_ego_pretraining_on_a_row_subset(synthetic_root, tmp_path):
    """pretrain.decode_rows: a training step decodes R rows per scene, drawn among the agents with a
    loss-target cell (only they are scored), and the run trains; the config check refuses it for a
    joint backbone and a value below 1."""
    config = load_config(["sumo/autobot_ego/pretrain.yaml"], tiny(
        synthetic_root, tmp_path / "p", "pretrain.decode_rows=2", "trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=1",
    ))
    data = datamodule(config)
    data.setup("fit")
    module = build_module(config, data)
    batch = module._masked(next(iter(data.train_dataloader())), train=True)
    rows = module.training_rows(batch)
    assert rows.shape == (batch["agent_mask"].shape[0], 2)
    eligible = batch["agent_mask"] & batch["target_mask"].any(-1)
    picked = eligible.gather(1, rows)
    assert (picked | (eligible.sum(1, keepdim=True) < 2)).all()  # eligible rows first
    loss = module.training_step(next(iter(data.train_dataloader())), 0)
    assert torch.isfinite(loss) and loss.requires_grad
    assert fit(config)["steps"] > 0
    with pytest.raises(ValueError, match="decode_rows is for autobot_ego"):
        load_config(["sumo/autobot_joint/pretrain.yaml"], ["pretrain.decode_rows=2"])
    with pytest.raises(ValueError, match="whole number >= 1"):
        load_config(["sumo/autobot_ego/pretrain.yaml"], ["pretrain.decode_rows=0"])
