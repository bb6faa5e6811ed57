"""Checkpoints (atomic save, load, resume), device choice, the missing-extra error and the job
kinds' availability listing."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, MissingExtraError, NotFoundError

torch = pytest.importorskip("torch")

from odoviz_server.training import checkpoints as ck  # noqa: E402
from odoviz_server.training import torch_support  # noqa: E402


def tiny_setup(seed: int = 0):
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.ReLU(), torch.nn.Linear(3, 2))
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.5)
    return model, opt, sched


def train_steps(model, opt, sched, rng: np.random.Generator, n: int) -> list[float]:
    out = []
    for _ in range(n):
        x = torch.from_numpy(rng.normal(size=(8, 4)).astype(np.float32))
        loss = (model(torch.nn.functional.dropout(x, 0.3)) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        out.append(loss.item())
    return out


def test_resume_continues_exactly_the_uninterrupted_run(tmp_path):
    model, opt, sched = tiny_setup()
    rng = np.random.default_rng(5)
    straight = train_steps(model, opt, sched, rng, 6)

    model, opt, sched = tiny_setup()
    rng = np.random.default_rng(5)
    first = train_steps(model, opt, sched, rng, 3)
    path = tmp_path / "checkpoint" / "last.pt"
    ck.save_checkpoint(path, model=model, epoch=3, step=3, curve=[{"loss": v} for v in first], config={"a": 1},
                       optimizer=opt, scheduler=sched, generator=rng, extra={"best": 1.5})
    torch.manual_seed(999)  # a fresh process would have other generator states
    model2, opt2, sched2 = tiny_setup(seed=42)
    rng2 = np.random.default_rng(0)
    loaded = ck.load_checkpoint(path)
    ck.resume_into(loaded, model=model2, optimizer=opt2, scheduler=sched2, generator=rng2)
    assert (loaded.epoch, loaded.step, loaded.config, loaded.extra) == (3, 3, {"a": 1}, {"best": 1.5})
    assert sched2.get_last_lr() == sched.get_last_lr()
    rest = train_steps(model2, opt2, sched2, rng2, 3)
    assert [r["loss"] for r in loaded.curve] + rest == pytest.approx(straight, rel=1e-6)


def test_a_failed_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    model, opt, sched = tiny_setup()
    path = tmp_path / "last.pt"
    ck.save_checkpoint(path, model=model, epoch=1, step=10, curve=[], config={})

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(path, model=model, epoch=2, step=20, curve=[], config={})
    monkeypatch.undo()
    assert ck.load_checkpoint(path).epoch == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # no temp file left behind


def test_bad_checkpoints_are_typed_errors(tmp_path):
    with pytest.raises(NotFoundError):
        ck.load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfError, match="cannot be read"):
        ck.load_checkpoint(tmp_path / "junk.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ConfError, match="not an odoviz training checkpoint"):
        ck.load_checkpoint(tmp_path / "other.pt")


def test_resume_into_another_architecture_is_a_conf_error(tmp_path):
    model, _, _ = tiny_setup()
    ck.save_checkpoint(tmp_path / "c.pt", model=model, epoch=1, step=1, curve=[], config={})
    with pytest.raises(ConfError, match="do not fit this model"):
        ck.resume_into(ck.load_checkpoint(tmp_path / "c.pt"), model=torch.nn.Linear(4, 2))


def test_find_job_checkpoint_checks_the_id_and_the_file(tmp_path):
    with pytest.raises(ConfError, match="not a job id"):
        ck.find_job_checkpoint(tmp_path, "../../etc")
    job = "ab" * 16
    with pytest.raises(NotFoundError, match="no checkpoint"):
        ck.find_job_checkpoint(tmp_path, job)
    work = tmp_path / "jobs" / job / "work"
    model, _, _ = tiny_setup()
    ck.save_checkpoint(ck.job_checkpoint_path(work), model=model, epoch=1, step=1, curve=[], config={})
    assert ck.find_job_checkpoint(tmp_path, job) == tmp_path / "jobs" / job / "checkpoint" / "last.pt"


def test_pick_device():
    assert torch_support.pick_device("cpu").type == "cpu"
    assert torch_support.pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfError, match="expected 'auto', 'cpu' or 'cuda'"):
        torch_support.pick_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfError, match="no CUDA GPU"):
            torch_support.pick_device("cuda")
    assert torch_support.describe_device(torch.device("cpu"))["device"] == "cpu"


def test_seeding_repeats_the_draws():
    a = torch_support.seed_everything(7)
    first = (a.random(), float(torch.rand(1)))
    b = torch_support.seed_everything(7)
    assert (b.random(), float(torch.rand(1))) == first


def hide_torch(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name.split(".")[0] == "torch" else real(name, *a))


def test_without_torch_require_torch_names_the_extra(monkeypatch):
    hide_torch(monkeypatch)
    with pytest.raises(MissingExtraError) as info:
        torch_support.require_torch("job kind 'train_descriptor'")
    assert "odoviz-server[train]" in info.value.message and info.value.http_status == 501
    assert info.value.to_dict()["extra"] == "train"


def test_kinds_say_they_need_the_extra_and_refuse_submissions_without_it(monkeypatch):
    from odoviz_server.plugins.training.descriptor_jobs import EmbedKind, TrainDescriptorKind

    for kind in (TrainDescriptorKind, EmbedKind):
        described = kind().describe()
        assert described["requires_extra"] == "train" and described["available"] is True
        assert described["params_schema"]["properties"]["device"]["enum"] == ["auto", "cpu", "cuda"]
    hide_torch(monkeypatch)
    assert TrainDescriptorKind().describe()["available"] is False
    with pytest.raises(MissingExtraError, match=r"job kind 'train_descriptor' needs .*odoviz-server\[train\]"):
        TrainDescriptorKind().parse_params({})


def test_bad_training_params_are_named():
    from odoviz_server.plugins.training.descriptor_jobs import TrainDescriptorKind

    with pytest.raises(ConfError, match="params.loss"):
        TrainDescriptorKind().parse_params({"loss": "semi_hard"})
    with pytest.raises(ConfError, match="params.L: Input should be greater than or equal to 2"):
        TrainDescriptorKind().parse_params({"L": 1})


def test_splits_are_contiguous_with_gaps_of_g_minus():
    from odoviz_server.training.data import split_classes

    s = split_classes(30, 0.2, 0.25, gap=1)
    assert [(s[k].lo, s[k].hi) for k in ("train", "val", "test")] == [(0, 16), (17, 23), (24, 30)]
    with pytest.raises(ConfError, match="cannot hold"):
        split_classes(8, 1 / 3, 0.33, gap=5)


def test_model_weights_file_loads_into_the_backbone(tmp_path: Path):
    from odoviz_server.training.model import DescriptorNet, load_backbone_weights
    from odoviz_server.training.params import ModelParams

    params = ModelParams(backbone="resnet18", conv_blocks=0, embedding_dim=8)
    source = DescriptorNet(params)
    # A torchvision-format file (as a lab's ImageNet copy would be), with a classifier to ignore.
    state = {k.removeprefix("net."): v for k, v in source.backbone.state_dict().items()}
    torch.save({**state, "fc.weight": torch.zeros(1000, 512)}, tmp_path / "resnet18.pth")
    target = DescriptorNet(params)
    counts = load_backbone_weights(target, tmp_path / "resnet18.pth")
    assert counts["missing"] == 0 and counts["ignored"] == 1
    assert torch.equal(target.backbone.net.conv1.weight, source.backbone.net.conv1.weight)
    torch.save({"unrelated": torch.zeros(3)}, tmp_path / "bad.pth")
    with pytest.raises(ConfError, match="none of its 1 tensors fits"):
        load_backbone_weights(target, tmp_path / "bad.pth")


@pytest.mark.parametrize("backbone", ["tiny", "resnet18"])
def test_descriptor_net_outputs_unit_vectors(backbone):
    from odoviz_server.training.model import DescriptorNet
    from odoviz_server.training.params import ModelParams

    net = DescriptorNet(ModelParams(backbone=backbone, conv_blocks=2, block_channels=8, embedding_dim=12,
                                    tiny_width=4)).eval()
    y = net(torch.rand(3, 3, 64, 96))
    assert y.shape == (3, 12)
    assert torch.allclose(y.norm(dim=1), torch.ones(3), atol=1e-5)
