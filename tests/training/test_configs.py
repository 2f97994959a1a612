from pathlib import Path

import pytest

from rmp.training.config import CONFIG_DIR, load_config

FILES = sorted(str(p.relative_to(CONFIG_DIR)) for p in CONFIG_DIR.glob("*/*/*.yaml") if p.stem != "model")


@pytest.mark.parametrize("name", FILES)
def test_every_shipped_config_loads(name):
    config = load_config([name])
    assert config.model.name == Path(name).parent.name
    assert config.stage in ("pretrain", "finetune", "scratch")
    assert (config.stage == "pretrain") == (config.mask.task == "pretrain")


def test_dataset_groups_override_the_shared_model_config():
    nuscenes = load_config(["nuscenes/autobot_joint/scratch.yaml"])
    assert nuscenes.model.num_modes == 10 and nuscenes.eval.convention == "nuscenes"
    assert nuscenes.data.root == "data/nuscenes"
    interaction = load_config(["interaction/autobot_joint/finetune.yaml"])
    assert interaction.eval.agents == "scored" and interaction.model.hidden_dim == 128
