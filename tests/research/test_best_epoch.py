"""tasks.core.best_epoch: the kept validation choice of a training run."""
import json

import pytest
import torch

from tasks.core.best_epoch import BestEpoch


def _offer_all(best, values):
    """Offer epochs 0.. with ``values``; the state saved is the epoch number as a tensor."""
    return [best.offer(e, v, lambda e=e: {"w": torch.tensor(float(e))}) for e, v in enumerate(values)]


def test_ties_go_where_asked_and_lower_is_better_works(tmp_path):
    later = BestEpoch(tmp_path / "a.pt", tmp_path / "a.json", "acc", higher=True, ties_to_later=True)
    assert _offer_all(later, [0.5, 0.7, 0.7, 0.6]) == [True, True, True, False]
    assert later.chosen() == {"metric": "acc", "value": 0.7, "epoch": 2, "split": "val"}
    assert torch.load(later.weights, weights_only=True)["w"].item() == 2.0  # the weights the record names
    earlier = BestEpoch(tmp_path / "b.pt", tmp_path / "b.json", "acc", higher=True, ties_to_later=False)
    assert _offer_all(earlier, [0.5, 0.7, 0.7, 0.6]) == [True, True, False, False]
    assert earlier.chosen()["epoch"] == 1
    low = BestEpoch(tmp_path / "c.pt", tmp_path / "c.json", "aee", higher=False, ties_to_later=False)
    _offer_all(low, [3.0, 2.0, 2.5, float("nan")])  # a NaN score never replaces a real one
    assert low.chosen()["epoch"] == 1 and low.chosen()["value"] == 2.0


def test_state_is_built_only_when_kept_and_half_written_choices_are_not_read(tmp_path):
    best = BestEpoch(tmp_path / "w.pt", tmp_path / "w.json", "acc", higher=True, ties_to_later=False)
    assert best.chosen() is None
    built = []
    best.offer(0, 0.5, lambda: built.append(0) or {"w": torch.zeros(1)})
    best.offer(1, 0.4, lambda: built.append(1) or {"w": torch.ones(1)})
    assert built == [0]  # a worse epoch's state is never built or written
    # a record without its weights (weights deleted or never written) is no choice
    best.weights.unlink()
    assert best.chosen() is None
    # weights without a record (interrupted between the two writes of the first choice) neither
    best.record.unlink()
    torch.save({"w": torch.zeros(1)}, best.weights)
    assert best.chosen() is None and best.improves(-1.0)
    best.offer(3, 0.1, lambda: {"w": torch.full((1,), 3.0)})
    assert json.loads(best.record.read_text())["epoch"] == 3 and not list(tmp_path.glob("*.partial"))
    best.forget()
    assert not best.weights.exists() and not best.record.exists() and best.chosen() is None


def test_a_tie_is_broken_by_the_lower_second_score(tmp_path):
    """Validation accuracy 1.0 at epochs 1, 2 and 3 (a saturated split): the epoch with the
    lowest validation loss among them is kept, not the first one that reached 1.0."""
    best = BestEpoch(tmp_path / "t.pt", tmp_path / "t.json", "accuracy", higher=True, ties_to_later=False, tie_metric="loss")
    accs, losses = [0.8, 1.0, 1.0, 1.0, 0.9], [0.9, 0.40, 0.20, 0.30, 0.10]
    kept = [best.offer(e, a, lambda e=e: {"w": torch.tensor(float(e))}, tie=l) for e, (a, l) in enumerate(zip(accs, losses))]
    assert kept == [True, True, True, False, False]  # a lower loss never outweighs a lower accuracy (epoch 4)
    assert best.chosen() == {"metric": "accuracy", "value": 1.0, "epoch": 2, "split": "val", "tie_metric": "loss", "tie_value": 0.2}
    assert torch.load(best.weights, weights_only=True)["w"].item() == 2.0
    # an equal tie-break score falls back to ties_to_later; a NaN one never replaces
    assert not best.improves(1.0, 0.2) and not best.improves(1.0, float("nan")) and best.improves(1.0, 0.19)
    # a tie-break score needs a named tie metric
    plain = BestEpoch(tmp_path / "p.pt", tmp_path / "p.json", "accuracy", higher=True, ties_to_later=False)
    with pytest.raises(ValueError, match="tie_metric"):
        plain.offer(0, 1.0, lambda: {"w": torch.zeros(1)}, tie=0.5)


def test_a_full_disk_says_so_and_leaves_no_partial_file(tmp_path, monkeypatch):
    """A short write (torch reports it as RuntimeError "unexpected pos ...") on a full disk: an
    OSError naming the file and the free space, the partial file removed, the old file intact."""
    import errno
    import shutil
    from collections import namedtuple

    import torch

    from tasks.core.checkpoint import save_atomic

    path = tmp_path / "last.ckpt"
    save_atomic({"a": torch.zeros(3)}, path)
    before = path.read_bytes()

    def short_write(obj, f):
        f.write(b"half a file")
        raise RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 3137536 vs 3137428")

    monkeypatch.setattr(torch, "save", short_write)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: namedtuple("u", "total used free")(10 ** 9, 10 ** 9, 1024))
    with pytest.raises(OSError, match="no space left on the device") as e:
        save_atomic({"a": torch.ones(3)}, path)
    assert e.value.errno == errno.ENOSPC
    assert path.read_bytes() == before and not (tmp_path / "last.ckpt.partial").exists()


def test_a_corrupt_best_epoch_record_names_itself(tmp_path):
    import torch

    from tasks.core.best_epoch import BestEpoch
    from tasks.core.checkpoint import CheckpointError

    best = BestEpoch(tmp_path / "best.pt", tmp_path / "best.json", "acc", True, ties_to_later=False)
    best.offer(0, 0.5, lambda: {"w": torch.zeros(1)})
    (tmp_path / "best.json").write_text('{"metric": "acc", "val')
    with pytest.raises(CheckpointError, match="best.json: this best-epoch record is corrupt .*delete it"):
        best.chosen()


def test_a_flipped_byte_in_best_epoch_weights_is_refused(tmp_path):
    import torch

    from tasks.core.checkpoint import CheckpointError, load_weights, save_atomic
    from tests.conftest import flip_a_weight_byte

    best = tmp_path / "best.pt"
    save_atomic({"net": {"w": torch.arange(4096, dtype=torch.float32)}}, best)
    assert set(load_weights(best)) == {"net"}
    flip_a_weight_byte(best)
    with pytest.raises(CheckpointError, match="CRC mismatch"):
        load_weights(best)
