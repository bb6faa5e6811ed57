"""The scene VAE (odoviz_server/training/vae.py, dip.py, vae_training.py): the DIP-I / DIP-II
regulariser and the KL term against hand computations, the encoder's shapes at 64 and 128 pixels,
early stopping, and a checkpoint/resume that continues the same curve. Models here are narrow
(``width`` 2–4 channels) so the file runs in seconds on a CPU."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server.errors import ConfError, NotFoundError

torch = pytest.importorskip("torch")

from odoviz_server.training import checkpoints  # noqa: E402
from odoviz_server.training.dip import (  # noqa: E402
    LossConfig,
    batch_covariance,
    dip_regulariser,
    kl_divergence,
    vae_loss,
)
from odoviz_server.training.scene_data import split_indices  # noqa: E402
from odoviz_server.training.vae import (  # noqa: E402
    ConvVAE,
    Im2colConv,
    VAEConfig,
    VAEEncoder,
    load_vae,
    save_vae,
)
from odoviz_server.training.vae_training import (  # noqa: E402
    BEST_FILE,
    EarlyStopping,
    TrainConfig,
    TrainHooks,
    TrainingCancelled,
    train_vae,
)

CPU = torch.device("cpu")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: these models are tiny, and on a shared 2-core machine OpenMP's thread
    hand-offs cost more than they save (and put back torch's count for the other tests)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)

# -- the DIP regulariser and the KL term --------------------------------------------------------------
#: Three samples, two latent dimensions. mean(μ) = (1, 1); centred rows (0, −1), (−1, 0), (1, 1), so
#: Cov[μ] = (1/3)·[[2, 1], [1, 2]] (divided by B = 3).
MU = [[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]
#: σ² per sample: mean over the batch is (1, 1), so DIP-II's Cov_q[z] = Cov[μ] + I = [[5/3, 1/3], [1/3, 5/3]].
SIGMA2 = [[0.5, 1.0], [1.5, 1.0], [1.0, 1.0]]


def _batch() -> tuple[torch.Tensor, torch.Tensor]:
    return torch.tensor(MU, dtype=torch.float64), torch.log(torch.tensor(SIGMA2, dtype=torch.float64))


def test_batch_covariance_is_the_hand_computed_one():
    mu, _ = _batch()
    assert torch.allclose(batch_covariance(mu), torch.tensor([[2 / 3, 1 / 3], [1 / 3, 2 / 3]], dtype=torch.float64))
    assert np.allclose(batch_covariance(mu).numpy(), np.cov(np.array(MU).T, bias=True))


def test_dip_i_by_hand():
    # λ_od = 2: off-diagonal 2·(2·(1/3)²) = 4/9; λ_d = 3: diagonal 3·(2·(2/3 − 1)²) = 6/9.
    mu, logvar = _batch()
    assert float(dip_regulariser(mu, logvar, "dip_i", lambda_od=2.0, lambda_d=3.0)) == pytest.approx(10 / 9)
    assert float(dip_regulariser(mu, logvar, "dip_i", 2.0, 0.0)) == pytest.approx(4 / 9)
    assert float(dip_regulariser(mu, logvar, "dip_i", 0.0, 3.0)) == pytest.approx(6 / 9)


def test_dip_ii_by_hand():
    # Cov_q[z] = [[5/3, 1/3], [1/3, 5/3]]: off-diagonal 2·(2·(1/3)²) = 4/9, diagonal 3·(2·(2/3)²) = 24/9.
    mu, logvar = _batch()
    assert float(dip_regulariser(mu, logvar, "dip_ii", lambda_od=2.0, lambda_d=3.0)) == pytest.approx(28 / 9)


def test_dip_ii_is_dip_i_plus_the_mean_posterior_variance_on_the_diagonal():
    rng = np.random.default_rng(1)
    mu_np, var_np = rng.normal(size=(7, 4)), rng.uniform(0.2, 2.0, size=(7, 4))
    cov = np.cov(mu_np.T, bias=True) + np.diag(var_np.mean(0))
    off = cov - np.diag(np.diag(cov))
    expected = 5.0 * (off**2).sum() + 7.0 * ((np.diag(cov) - 1) ** 2).sum()
    got = dip_regulariser(torch.tensor(mu_np), torch.log(torch.tensor(var_np)), "dip_ii", 5.0, 7.0)
    assert float(got) == pytest.approx(expected)


def test_the_plain_vae_has_no_dip_term():
    mu, logvar = _batch()
    assert float(dip_regulariser(mu, logvar, "vae", 10.0, 100.0)) == 0.0


def test_kl_is_the_closed_form():
    # One dimension each: μ = 1, σ² = 1 → ½·1; μ = 0, σ² = e → ½(e − 1 − 1); summed over dimensions.
    mu = torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    logvar = torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    assert kl_divergence(mu, logvar).tolist() == pytest.approx([0.5 + 0.5 * (math.e - 2), 0.0])
    rng = np.random.default_rng(2)
    mu_r, logvar_r = torch.tensor(rng.normal(size=(5, 3))), torch.tensor(rng.normal(size=(5, 3)))
    q = torch.distributions.Normal(mu_r, torch.exp(0.5 * logvar_r))
    p = torch.distributions.Normal(torch.zeros(5, 3, dtype=torch.float64), torch.ones(5, 3, dtype=torch.float64))
    assert torch.allclose(kl_divergence(mu_r, logvar_r), torch.distributions.kl_divergence(q, p).sum(1))


def test_the_loss_adds_its_terms():
    mu, logvar = _batch()
    x = torch.zeros(3, 3, 2, 2, dtype=torch.float64)
    recon = torch.full_like(x, 0.5)  # 12 values of 0.25 per image
    terms = vae_loss(recon, x, mu, logvar, LossConfig("dip_i", 2.0, 3.0, beta=2.0))
    kl = float(kl_divergence(mu, logvar).mean())
    assert float(terms["reconstruction"]) == pytest.approx(3.0)
    assert float(terms["loss"]) == pytest.approx(3.0 + 2.0 * kl + 10 / 9)
    with pytest.raises(ConfError, match="variant"):
        LossConfig("beta")  # type: ignore[arg-type]


# -- the network ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("size, side", [(64, 1), (128, 2)])
def test_encoder_shapes(size, side):
    vae = ConvVAE(VAEConfig(image_size=size))
    assert vae.config.channels == (32, 64, 128, 256, 512, 1024)
    x = torch.rand(2, 3, size, size)
    with torch.no_grad():
        assert tuple(vae.encoder(x).shape) == (2, 1024, side, side)
        recon, mu, logvar = vae.eval()(x)
    assert tuple(mu.shape) == tuple(logvar.shape) == (2, 128)
    assert tuple(recon.shape) == (2, 3, size, size) and 0 <= float(recon.min()) <= float(recon.max()) <= 1
    strided = [m for m in vae.encoder if isinstance(m, torch.nn.Conv2d)]
    assert len(strided) == 6 and all(m.stride == (2, 2) for m in strided)


def test_bad_sizes_are_refused():
    with pytest.raises(ConfError, match="multiple of"):
        VAEConfig(image_size=96)


@pytest.mark.parametrize("size, im2col", [(64, 2), (128, 1)])
def test_the_fused_encoder_gives_mu(size, im2col):
    vae = ConvVAE(VAEConfig(image_size=size, width=4))
    vae.train()(torch.rand(8, 3, size, size))  # moves BatchNorm's running statistics off their defaults
    vae.eval()
    x = torch.rand(3, 3, size, size)
    encoder = VAEEncoder(vae)
    with torch.no_grad():
        assert torch.allclose(encoder(x), vae.encode(x)[0], atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in encoder.modules())
    # the blocks with outputs of at most 2×2 pixels run as one matrix product (im2col)
    assert sum(isinstance(m, Im2colConv) for m in encoder.encoder) == im2col


def test_weights_file_round_trip(tmp_path):
    vae = ConvVAE(VAEConfig(width=2, latent_dim=8))
    save_vae(tmp_path / "v.pt", vae, {"note": "x"})
    again, info = load_vae(tmp_path / "v.pt")
    assert info == {"note": "x"} and again.config == vae.config
    assert all(torch.equal(a, b) for a, b in zip(vae.state_dict().values(), again.state_dict().values(), strict=True))
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ConfError, match="cannot be read"):
        load_vae(tmp_path / "junk.pt")
    with pytest.raises(NotFoundError):
        load_vae(tmp_path / "missing.pt")


# -- training ---------------------------------------------------------------------------------------------
def test_early_stopping_counts_epochs_without_a_new_best():
    stop = EarlyStopping(patience=2)
    seen = [(v, stop.update(v, epoch), stop.should_stop) for epoch, v in enumerate([5.0, 4.0, 4.5, 3.9, 4.0, 4.0], 1)]
    assert [s[1] for s in seen] == [True, True, False, True, False, False]
    assert [s[2] for s in seen] == [False, False, False, False, False, True]
    assert (stop.best, stop.best_epoch) == (3.9, 4)
    assert not EarlyStopping(1).update(float("nan"), 1)
    assert EarlyStopping.from_state(2, stop.state()) == stop


def test_split_is_seeded_and_disjoint():
    train, val = split_indices(20, 0.25, seed=3)
    assert len(val) == 5 and sorted({*train, *val}) == list(range(20))
    assert np.array_equal(val, split_indices(20, 0.25, seed=3)[1])
    assert not np.array_equal(val, split_indices(20, 0.25, seed=4)[1])
    with pytest.raises(ConfError):
        split_indices(2, 0.5, 0)


def _images(n: int = 24, size: int = 64) -> np.ndarray:
    """Smooth coloured blobs: something a tiny VAE can learn a little of in two epochs."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size] / size
    out = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        cx, cy = rng.uniform(0.2, 0.8, 2)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 0.05)
        out[i] = (blob[..., None] * rng.uniform(80, 255, 3)).astype(np.uint8)
    return out


SMALL = VAEConfig(width=2, latent_dim=8)
SPLIT = (np.arange(18), np.arange(18, 24))


def _train(tmp: Path, epochs: int, **kwargs) -> dict:
    (tmp / "work").mkdir(parents=True, exist_ok=True)
    return train_vae(_images(), SPLIT, SMALL, LossConfig("dip_ii", 1.0, 1.0), TrainConfig(epochs=epochs, batch_size=6),
                     device=CPU, workdir=tmp / "work", checkpoint=tmp / "checkpoint" / "last.pt", **kwargs)


def test_training_writes_weights_curve_and_reconstructions(tmp_path):
    result = _train(tmp_path, 2)
    assert result["epochs"] == 2 and result["steps"] == 6 and result["best_epoch"] in (1, 2)
    curve = json.loads((tmp_path / "work" / "curve.json").read_text())
    assert [r["epoch"] for r in curve] == [1, 2] and all(math.isfinite(r["validation_loss"]) for r in curve)
    png = cv2.imread(str(tmp_path / "work" / result["files"]["reconstructions"]["validation"]))
    assert png.shape == (2 * 128, 6 * 128, 3)  # 2 rows (inputs, reconstructions) × the 6 validation images
    vae, _ = load_vae(tmp_path / "work" / "vae.pt")
    assert vae.config == SMALL and (tmp_path / "checkpoint" / BEST_FILE).is_file()


def test_resume_continues_the_same_curve(tmp_path):
    straight = _train(tmp_path / "a", 3)
    _train(tmp_path / "b", 2)
    resumed_from = checkpoints.load_checkpoint(tmp_path / "b" / "checkpoint" / "last.pt")
    assert resumed_from.epoch == 2 and len(resumed_from.curve) == 2
    resumed = _train(tmp_path / "c", 3, resume=resumed_from, resume_best=tmp_path / "b" / "checkpoint" / BEST_FILE)
    a = json.loads((tmp_path / "a" / "work" / "curve.json").read_text())
    c = json.loads((tmp_path / "c" / "work" / "curve.json").read_text())
    keys = ["epoch", "step", "train_loss", "validation_loss", "validation_dip"]
    assert [r[k] for r in c for k in keys] == pytest.approx([r[k] for r in a for k in keys], rel=1e-5)
    assert resumed["epochs"] == straight["epochs"] == 3 and resumed["steps"] == straight["steps"]


def test_resume_on_other_images_is_refused(tmp_path):
    _train(tmp_path / "b", 1)
    old = checkpoints.load_checkpoint(tmp_path / "b" / "checkpoint" / "last.pt")
    (tmp_path / "c" / "work").mkdir(parents=True)
    with pytest.raises(ConfError, match="n_images"):
        train_vae(_images(30), (np.arange(24), np.arange(24, 30)), SMALL, LossConfig("dip_ii", 1.0, 1.0),
                  TrainConfig(epochs=2, batch_size=6), device=CPU, workdir=tmp_path / "c" / "work",
                  checkpoint=tmp_path / "c" / "checkpoint" / "last.pt", resume=old)
    with pytest.raises(ConfError, match="split"):  # the same images, another validation set (seed)
        train_vae(_images(), (np.arange(1, 19), np.array([0, 19, 20, 21, 22, 23])), SMALL,
                  LossConfig("dip_ii", 1.0, 1.0), TrainConfig(epochs=2, batch_size=6), device=CPU,
                  workdir=tmp_path / "c" / "work", checkpoint=tmp_path / "c" / "checkpoint" / "last.pt", resume=old)


def test_cancel_stops_between_batches_and_keeps_the_last_checkpoint(tmp_path):
    calls = {"n": 0}

    def cancelled() -> bool:
        calls["n"] += 1
        return calls["n"] > 4  # epoch 1 has 3 batches: cancel in the second epoch

    with pytest.raises(TrainingCancelled, match="epoch 2"):
        _train(tmp_path, 5, hooks=TrainHooks(cancelled=cancelled))
    assert checkpoints.load_checkpoint(tmp_path / "checkpoint" / "last.pt").epoch == 1


def test_training_stops_early_and_keeps_the_best_epoch(tmp_path, monkeypatch):
    from odoviz_server.training import vae_training

    losses = iter([5.0, 3.0, 4.0, 4.5, 6.0, 1.0])  # best at epoch 2, then 2 epochs without a better one

    def fake_validation(*args, **kwargs):
        return {"loss": next(losses), "reconstruction": 0.0, "kl": 0.0, "dip": 0.0}

    monkeypatch.setattr(vae_training, "_evaluate", fake_validation)
    (tmp_path / "work").mkdir()
    result = train_vae(_images(), SPLIT, SMALL, LossConfig("vae"), TrainConfig(epochs=6, patience=2, batch_size=6),
                       device=CPU, workdir=tmp_path / "work", checkpoint=tmp_path / "checkpoint" / "last.pt")
    assert result["stopped_early"] and result["epochs"] == 4
    assert (result["best_epoch"], result["best_validation_loss"]) == (2, 3.0)
    _, info = load_vae(tmp_path / "work" / "vae.pt")
    assert info["epoch"] == 2
