"""``rmp export``: the exported program reproduces the checkpoint's predictions and reloads alone."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch
from test_stages import tiny

from rmp.cli import main
from rmp.data.loader import ScenarioDataset
from rmp.export import ExportError, MotionPredictor, export_checkpoint, predictor_inputs
from rmp.models import create_model
from rmp.training.checkpoints import load_module
from rmp.training.commands import fit
from rmp.training.config import load_config


@pytest.fixture(scope="module")
def scratch_run(synthetic_root, tmp_path_factory):
    run = tmp_path_factory.mktemp("export") / "scratch"
    return fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, run, "trainer.max_epochs=1")))


def test_exported_program_gives_the_checkpoints_predictions(scratch_run, synthetic_root, tmp_path, capsys):
    out = tmp_path / "model.pt2"
    assert main(["export", scratch_run["best"], str(out), "--data", str(synthetic_root), "--check", "3"]) == 0
    assert "max difference to the network" in capsys.readouterr().out and out.exists()
    program = torch.export.load(out).module()  # no rmp class needed to run it
    module = load_module(scratch_run["best"]).eval()
    dataset = ScenarioDataset(synthetic_root / "test", module.config["data"]["max_agents"], module.config["data"]["max_polylines"])
    for index in (0, 5, 17):  # scenes the export check did not all see
        batch = module._masked(dataset.__getitems__([index]), train=False)
        with torch.no_grad():
            expected = module(batch)  # the path rmp evaluate / predict take
            loc, scale, rho, logits = program(*predictor_inputs(batch, module.history_steps))
        torch.testing.assert_close(loc, expected["loc"], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(scale, expected["scale"], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(logits, expected["mode_logits"], atol=1e-4, rtol=1e-4)
        assert loc.shape[-2] == module.future_steps


def test_predictor_matches_the_network_for_ego_with_padding(synthetic_root):
    torch.manual_seed(0)
    network = create_model("autobot_ego", hidden_dim=32, num_heads=4, feedforward_dim=64, dropout=0.0).eval()
    torch.nn.init.normal_(network.decoder.output[-1].weight, std=0.1)
    predictor = MotionPredictor(network, 20, 30)
    from rmp.masking import Masker, MaskConfig

    masker = Masker(MaskConfig(task="motion"))
    batch = masker(ScenarioDataset(synthetic_root / "test", 6, 16).__getitems__([0, 1, 2]))
    with torch.no_grad():
        expected = network(batch, steps=torch.arange(20, 50))
        got = predictor(*predictor_inputs(batch, 20))
    torch.testing.assert_close(got[0], expected["loc"])
    torch.testing.assert_close(got[3], expected["mode_logits"])


def test_export_refuses_what_it_cannot_carry(synthetic_root, tmp_path):
    run = fit(load_config(["sumo/autobot_joint/pretrain.yaml"], tiny(synthetic_root, tmp_path / "pre", "trainer.max_epochs=1")))
    with pytest.raises(ExportError, match="a pretraining checkpoint"):
        export_checkpoint(run["best"], tmp_path / "x.pt2", synthetic_root)
    assert not (tmp_path / "x.pt2").exists()


def test_slim_checkpoint_predicts_like_the_full_one(scratch_run, synthetic_root, tmp_path):
    from rmp.training.checkpoints import read_checkpoint, slim_checkpoint

    slim = tmp_path / "slim.ckpt"
    slim_checkpoint(scratch_run["best"], slim)
    payload = read_checkpoint(slim)
    assert "optimizer_states" not in payload and slim.stat().st_size < 0.6 * Path(scratch_run["best"]).stat().st_size
    full, small = load_module(scratch_run["best"]).eval(), load_module(slim).eval()
    dataset = ScenarioDataset(synthetic_root / "test", full.config["data"]["max_agents"], full.config["data"]["max_polylines"])
    batch = full._masked(dataset.__getitems__([0, 1]), train=False)
    with torch.no_grad():
        torch.testing.assert_close(small(batch)["loc"], full(batch)["loc"], rtol=0, atol=0)


def test_slim_command(scratch_run, tmp_path, capsys):
    """``rmp slim CKPT OUT`` writes the slim checkpoint; a broken source is a clear error, nothing written."""
    from rmp.cli import main
    from rmp.training.checkpoints import read_checkpoint

    assert main(["slim", str(scratch_run["last"]), str(tmp_path / "s.ckpt")]) == 0
    assert "MB (from" in capsys.readouterr().out and "optimizer_states" not in read_checkpoint(tmp_path / "s.ckpt")
    broken = tmp_path / "broken.ckpt"
    broken.write_bytes(b"not a checkpoint")
    assert main(["slim", str(broken), str(tmp_path / "t.ckpt")]) == 1
    assert "broken.ckpt" in capsys.readouterr().err and not (tmp_path / "t.ckpt").exists()


@pytest.mark.parametrize("file,name,rows", [("autobot_ego_scratch_20min.ckpt", "autobot_ego", 1), ("hivt64_motion_scratch_seed2.ckpt", "hivt64", 8),
                                           ("autobot_joint_motion_scratch_seed0.ckpt", "autobot_joint", 8)])
def test_the_shipped_sumo_model_loads_and_predicts(synthetic_root, file, name, rows):
    shipped = Path(__file__).resolve().parents[2] / "models" / "sumo" / file
    module = load_module(shipped).eval()  # weights-only read
    assert module.config["model"]["name"] == name and module.config["mask"]["task"] == "motion"
    dataset = ScenarioDataset(synthetic_root / "test", module.config["data"]["max_agents"], module.config["data"]["max_polylines"])
    batch = module._masked(dataset.__getitems__([0, 1, 2]), train=False)
    with torch.no_grad():
        out = module(batch)
        prediction, probabilities, _, _ = module.future_outputs(batch, out)
    assert prediction.shape[:2] == (3, 6) and prediction.shape[2] in (1, rows) and prediction.shape[3:] == (30, 2)
    assert torch.isfinite(prediction).all()
    assert probabilities.max() > 1.0 / 6 + 0.01  # a trained mode head, not a uniform one


def test_compiled_export_equals_the_network_and_loads_alone(scratch_run, synthetic_root, tmp_path, capsys):
    """``rmp export --compile``: an AOTInductor package, checked against eager, run by torch alone."""
    from rmp.export import is_compiled_package, load_program

    out = tmp_path / "compiled.pt2"
    assert main(["export", scratch_run["best"], str(out), "--data", str(synthetic_root), "--check", "2", "--compile"]) == 0
    printed = capsys.readouterr().out
    if "not compiled" in printed:  # no C++ toolchain here: the fallback is the checked plain program
        assert not is_compiled_package(out) and "writing the plain program" in printed
        pytest.skip(f"AOTInductor could not compile on this machine: {printed.strip()}")
    assert "compiled program (AOTInductor)" in printed and is_compiled_package(out)
    compiled = torch._inductor.aoti_load_package(str(out))  # torch alone reads it
    assert type(load_program(out)) is type(compiled)
    module = load_module(scratch_run["best"]).eval()
    dataset = ScenarioDataset(synthetic_root / "test", module.config["data"]["max_agents"], module.config["data"]["max_polylines"])
    for index in (3, 11):
        batch = module._masked(dataset.__getitems__([index]), train=False)
        with torch.inference_mode():
            expected = module(batch)
            loc, scale, rho, logits = compiled(*predictor_inputs(batch, module.history_steps))
        torch.testing.assert_close(loc, expected["loc"], atol=1e-4, rtol=0)
        torch.testing.assert_close(logits, expected["mode_logits"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("failure", ["compiler", "different"])
def test_compile_falls_back_to_the_plain_program(scratch_run, synthetic_root, tmp_path, monkeypatch, failure):
    """A compilation that fails, or a compiled program that does not reproduce the network, leaves the
    checked plain program, and the summary says why."""
    from rmp.export import check_batches, is_compiled_package, load_program

    if failure == "compiler":
        def broken(program, package_path=None, **_):
            raise RuntimeError("C++ compile error: cc1plus not found\nmore detail")
        monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", broken)
    else:
        def shifted(program, package_path=None, **_):
            Path(package_path).write_bytes(b"compiled")
            return str(package_path)

        def load(path, **_):
            assert Path(path).read_bytes() == b"compiled"
            plain = program.module()
            return lambda *inputs: (plain(*inputs)[0] + 1e-3, *plain(*inputs)[1:])  # 1 mm off
        module = load_module(scratch_run["best"]).eval()
        example = check_batches(module, synthetic_root, "test", 1)[0]
        with torch.no_grad():
            program = torch.export.export(MotionPredictor(module.network, module.history_steps, module.future_steps).eval(),
                                          example, strict=False)
        monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", shifted)
        monkeypatch.setattr(torch._inductor, "aoti_load_package", load)
    out = tmp_path / "model.pt2"
    summary = export_checkpoint(scratch_run["best"], out, synthetic_root, check=2, compile=True)
    assert summary["kind"] == "program" and not is_compiled_package(out)
    expected = "cc1plus not found" if failure == "compiler" else "differs from the network by 0.001"
    assert expected in summary["fallback"] and summary["max_difference"] <= 1e-4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt2"]  # no package left behind
    loc = load_program(out)(*check_batches(load_module(scratch_run["best"]).eval(), synthetic_root, "test", 1)[0])[0]
    assert loc.shape[-1] == 2


def test_predict_compile_equals_eager(scratch_run, synthetic_root, tmp_path, monkeypatch):
    """``rmp predict --compile``: the torch.compile'd network, checked on the first batch, gives the
    predictions. Dynamo traces the real network here; the C++ kernels are left to the backend that
    skips the C++ build (``aot_eager``: 2 minutes less): inductor's own numbers are checked by the
    compiled export above, which builds the same kernels."""
    import functools

    import numpy as np

    monkeypatch.setattr(torch, "compile", functools.partial(torch.compile, backend="aot_eager"))
    eager, compiled = tmp_path / "eager.npz", tmp_path / "compiled.npz"
    assert main(["predict", scratch_run["best"], "--data", str(synthetic_root), "--batch-size", "64", "--out", str(eager)]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no fallback warning: the compiled network is used
        warnings.filterwarnings("ignore", message=".*(deprecated|Lightning|num_workers|treespec).*")
        assert main(["predict", scratch_run["best"], "--data", str(synthetic_root), "--batch-size", "64", "--compile",
                     "--out", str(compiled)]) == 0
    a, b = np.load(eager), np.load(compiled)
    np.testing.assert_allclose(b["prediction"], a["prediction"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(b["probabilities"], a["probabilities"], atol=1e-5, rtol=0)


@pytest.mark.parametrize("failure", ["compiler", "different"])
def test_checked_compile_falls_back_to_eager(scratch_run, synthetic_root, monkeypatch, failure):
    from rmp.evaluation.predictions import CheckedCompile

    module = load_module(scratch_run["best"]).eval()
    dataset = ScenarioDataset(synthetic_root / "test", module.config["data"]["max_agents"], module.config["data"]["max_polylines"])
    batch = module._masked(dataset.__getitems__([0, 1, 2]), train=False)
    with torch.no_grad():
        expected = module(batch)

    def fake_compile(network, **_):
        if failure == "compiler":
            def broken(*args, **kwargs):
                raise RuntimeError("InductorError: C++ compile error\ndetails")
            return broken
        return lambda *args, **kwargs: {**network(*args, **kwargs), "loc": network(*args, **kwargs)["loc"] + 0.01}

    monkeypatch.setattr(torch, "compile", fake_compile)
    module.network = checked = CheckedCompile(module.network)
    with pytest.warns(UserWarning, match="runs eager") as caught, torch.no_grad():
        first = module(batch)
        second = module(batch)  # eager from now on, no second warning
    assert len([w for w in caught if "runs eager" in str(w.message)]) == 1
    assert checked.state == "eager" and ("C++ compile error" if failure == "compiler" else "differs from eager by 0.01") in checked.reason
    for out in (first, second):
        torch.testing.assert_close(out["loc"], expected["loc"], rtol=0, atol=0)
