"""Configs and datasets that cannot be trained are refused before any training, naming the problem."""

import json

import pytest

from temu_models.config import ConfigError, ModelConfig, RunConfig, TrainConfig
from temu_models.data import DatasetError, load


def test_unknown_modality_is_named():
    with pytest.raises(ConfigError, match="sonar"):
        ModelConfig(modalities=["tactile", "sonar"]).validate()


def test_modality_missing_from_dataset_is_named():
    with pytest.raises(ConfigError, match="side_cam"):
        ModelConfig(modalities=["side_cam"], kind="pool_mlp").validate(available=["tactile", "ft"])


def test_missing_pretrained_weights_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="resnet50.pt"):
        ModelConfig(encoder="resnet50", encoder_weights=str(tmp_path / "resnet50.pt")).validate()
    with pytest.raises(ConfigError, match="encoder_weights"):
        ModelConfig(encoder="clip_vitl14").validate()


def test_unknown_config_keys_are_named(tmp_path):
    p = tmp_path / "run.json"
    p.write_text(json.dumps({"model": {"kind": "bottleneck", "layerz": 2}}))
    with pytest.raises(ConfigError, match="layerz"):
        RunConfig.load(p)
    p.write_text(json.dumps({"train": {"split": "objects"}, "extra": 1}))
    with pytest.raises(ConfigError, match="extra"):
        RunConfig.load(p)
    with pytest.raises(ConfigError, match="weather"):
        TrainConfig(split="weather").validate()
    with pytest.raises(ConfigError, match="missing.json"):
        RunConfig.load(tmp_path / "missing.json")


def test_a_folder_that_is_not_a_dataset_is_refused(tmp_path):
    with pytest.raises(DatasetError, match="spec.json"):
        load(tmp_path)
