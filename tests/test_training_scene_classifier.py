"""The scene classifier (odoviz_server/training/scene_classifier.py): the labels CSV, the stratified
split, the confusion matrix, and the linear head on a separable toy set of latents."""

from __future__ import annotations

import numpy as np
import pytest

from odoviz_server.errors import ConfError, NotFoundError, ParseError, PathError

torch = pytest.importorskip("torch")

from odoviz_server.training.scene_classifier import (  # noqa: E402
    HeadConfig,
    confusion_matrix,
    evaluate_head,
    read_labels,
    stratified_split,
    train_linear_head,
    vae_weights_of_job,
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_confusion_matrix_rows_are_true_classes():
    m = confusion_matrix(np.array([0, 0, 1, 2, 2, 2]), np.array([0, 1, 1, 2, 2, 0]), 3)
    assert m.tolist() == [[1, 1, 0], [0, 1, 0], [1, 0, 2]]


def test_stratified_split_holds_out_a_share_of_every_class():
    labels = np.array([0] * 9 + [1] * 6 + [2] * 3)
    train, val = stratified_split(labels, 1 / 3, seed=0)
    assert np.bincount(labels[val]).tolist() == [3, 2, 1] and len(train) + len(val) == 18
    assert not set(train) & set(val)
    assert np.array_equal(val, stratified_split(labels, 1 / 3, seed=0)[1])
    with pytest.raises(ConfError):
        stratified_split(labels, 1.0, 0)


def _toy(n_per_class: int = 30, dim: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Three well separated Gaussian clusters of 'latents': class c is offset by 4 on dimensions
    10c … 10c + 9, with noise of deviation 0.5 everywhere (and a common offset, which the head's
    standardisation must undo)."""
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(3), n_per_class)
    centres = np.zeros((3, dim))
    for c in range(3):
        centres[c, 10 * c:10 * c + 10] = 4.0
    return (centres[labels] + 0.5 * rng.normal(size=(len(labels), dim)) + 3.0).astype(np.float32), labels


def test_the_head_separates_a_separable_toy_set():
    features, labels = _toy()
    split = stratified_split(labels, 1 / 3, seed=1)
    head = train_linear_head(features, labels, 3, split, HeadConfig(epochs=200, patience=10, seed=0))
    assert head.weight.shape == (3, 128) and head.bias.shape == (3,)
    result = evaluate_head(head, features, labels, split[1], ["rural", "suburban", "urban"])
    assert result["accuracy"] == 1.0 and result["images"] == 30
    assert result["confusion_matrix"] == [[10, 0, 0], [0, 10, 0], [0, 0, 10]]
    # The folded weights apply to raw latents: the same answer as a torch linear layer with them.
    layer = torch.nn.Linear(128, 3)
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(head.weight))
        layer.bias.copy_(torch.from_numpy(head.bias))
        torch_pred = layer(torch.from_numpy(features.astype(np.float64)).float()).argmax(1).numpy()
    assert np.array_equal(torch_pred, head.predict(features))
    assert head.best_epoch <= head.epochs <= head.best_epoch + 10


def test_labels_csv(tmp_path):
    (tmp_path / "scid" / "img").mkdir(parents=True)
    for name in ("a.png", "b.png", "c.png"):
        (tmp_path / "scid" / "img" / name).write_bytes(b"")
    csv_path = tmp_path / "scid" / "labels.csv"
    csv_path.write_text("image,class\n# a comment\nimg/a.png,urban\n\nimg/b.png, rural\nimg/c.png,urban\n")
    labelled = read_labels(csv_path, tmp_path)
    assert labelled.labels.tolist() == [2, 0, 2] and labelled.names == ["img/a.png", "img/b.png", "img/c.png"]
    assert labelled.paths[0] == (tmp_path / "scid" / "img" / "a.png").resolve()

    csv_path.write_text("img/a.png,motorway\n")
    with pytest.raises(ParseError, match="motorway") as e:
        read_labels(csv_path, tmp_path)
    assert e.value.line == 1
    csv_path.write_text("img/a.png,urban\nimg/a.png,rural\n")
    with pytest.raises(ParseError, match="twice"):
        read_labels(csv_path, tmp_path)
    csv_path.write_text("../outside.png,urban\n")
    with pytest.raises(PathError):
        read_labels(csv_path, tmp_path)
    csv_path.write_text("img/missing.png,urban\n")
    with pytest.raises(NotFoundError):
        read_labels(csv_path, tmp_path)


def test_vae_of_a_job_needs_a_job_id(tmp_path):
    with pytest.raises(ConfError, match="not a job id"):
        vae_weights_of_job(tmp_path, "../../etc")
    with pytest.raises(NotFoundError):
        vae_weights_of_job(tmp_path, "0" * 32)
    weights = tmp_path / "jobs" / ("a" * 32) / "checkpoint" / "best.pt"
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"")
    assert vae_weights_of_job(tmp_path, "a" * 32) == weights  # an unfinished job: its best so far
    result = tmp_path / "jobs" / ("a" * 32) / "result" / "vae.pt"
    result.parent.mkdir(parents=True)
    result.write_bytes(b"")
    assert vae_weights_of_job(tmp_path, "a" * 32) == result
