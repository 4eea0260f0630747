"""Pretrained DINOv2 weights from a local folder (a ``save_pretrained`` snapshot, the layout a
downloaded ``facebook/dinov2-*`` has), named by the policy config's ``encoder.weights``; nothing is
downloaded.  Bad paths are one line naming the path."""

import pytest
import torch

from bridge.errors import ConfigError
from bridge.models.vision import DinoV2Encoder, load_dinov2
from bridge.policy import AdapterConfig, BridgePolicy, EncoderConfig, ExpertConfig, HeadConfig, PolicyConfig

TINY = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, patch_size=14)


@pytest.fixture
def saved(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(3)
    model = Dinov2Model(Dinov2Config(image_size=56, **TINY)).eval()
    with torch.no_grad():  # weights no fresh init could reproduce
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    folder = tmp_path / "dinov2-tiny"
    model.save_pretrained(folder)
    return folder, {k: v.clone() for k, v in model.state_dict().items()}


def test_policy_config_weights_load_a_local_folder(saved, tmp_path):
    folder, want = saved
    cfg = PolicyConfig(mode="rgb", encoder=EncoderConfig(weights=str(folder), image_size=56, dim=32, n_heads=4,
                                                         n_queries=4, perceiver_blocks=1),
                       base=ExpertConfig(adapter=AdapterConfig(n_heads=4), head=HeadConfig(down_dims=[16, 32])),
                       support=None, router=None).validate()
    policy = BridgePolicy(cfg)
    got = policy.encoder.vision.backbone.state_dict()
    assert set(got) == set(want)
    for k, v in want.items():
        assert torch.equal(got[k], v), k
    assert policy.encoder.vision.out_dim == 32 and policy.encoder.vision.n_tokens() == 16
    # the checkpoint carries the weights and the architecture: it reloads without the folder
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    folder.rename(tmp_path / "moved")
    again = BridgePolicy.from_pretrained(ckpt).encoder.vision.backbone.state_dict()
    for k, v in want.items():
        assert torch.equal(again[k], v), k


def test_local_folder_by_relative_path(saved, monkeypatch):
    folder, want = saved
    monkeypatch.chdir(folder.parent)
    enc = DinoV2Encoder(f"./{folder.name}", image_size=56)
    assert torch.equal(enc.backbone.embeddings.patch_embeddings.projection.weight,
                       want["embeddings.patch_embeddings.projection.weight"])


@pytest.mark.parametrize("bad", ["missing-folder/deeper/dino", "/nonexistent/dinov2-small", "./dinov2-small"])
def test_a_folder_that_does_not_exist_is_one_line_naming_it(bad, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as err:
        load_dinov2(bad)
    msg = str(err.value)
    assert msg == f"cannot load DINOv2 weights from local folder {bad!r}: no such folder"


def test_a_folder_without_a_model_is_one_line_naming_it(tmp_path):
    (tmp_path / "notes.txt").write_text("not a model")
    with pytest.raises(ConfigError) as err:
        DinoV2Encoder(str(tmp_path), image_size=56)
    msg = str(err.value)
    assert "\n" not in msg and f"local folder {str(tmp_path)!r}" in msg
