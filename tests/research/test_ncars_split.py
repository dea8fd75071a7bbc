"""The N-Cars-like set's appended training samples and its validation share (recognition data v7)."""
from __future__ import annotations

import json
import shutil

import pytest


def test_appended_training_samples_keep_the_others_bits(tmp_path):
    """``more_train`` adds files numbered on from the first training ones; every file written
    without it is the same, byte for byte, and the appended ones are new scenes."""
    from tasks.synthetic.recognition import write_ncars_like

    write_ncars_like(tmp_path / "a", 3, 2, seed=4)
    counts = write_ncars_like(tmp_path / "b", 3, 2, seed=4, more_train=2)
    assert counts == {"n-cars_train/cars": 5, "n-cars_train/background": 5, "n-cars_test/cars": 2, "n-cars_test/background": 2}
    old = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*.dat"))
    new = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*.dat"))
    assert len(old) == 10 and len(new) == 14 and set(old) < set(new)
    assert all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in old)
    added = [f for f in new if f not in old]
    assert sorted(f.name for f in added) == ["obj_00003_td.dat", "obj_00003_td.dat", "obj_00004_td.dat", "obj_00004_td.dat"]
    blobs = [(tmp_path / "b" / f).read_bytes() for f in new]
    assert len(set(blobs)) == len(blobs)  # no appended scene repeats another


def test_val_share_splits_each_class_of_the_training_folder(tmp_path):
    from tasks.data.recognition import ncars
    from tasks.synthetic.recognition import write_ncars_like

    write_ncars_like(tmp_path, 8, 1, seed=1)
    parts = {s: ncars(tmp_path, s, seed=3, val_share=0.25) for s in ("train", "val", "test")}
    tr, va = ({p for p, _ in parts[s].items} for s in ("train", "val"))
    assert not tr & va and len(tr | va) == 16 and len(va) == 4  # 2 of 8 per class
    assert sorted(label for _, label in parts["val"].items) == [0, 0, 1, 1] and len(parts["test"]) == 2
    assert len(ncars(tmp_path, "val", seed=3)) == 2  # the default, real data's 10 %: one per class here
    for bad in (0, 1, -0.1, 1.5):
        with pytest.raises(ValueError, match="val_share="):
            ncars(tmp_path, "val", val_share=bad)


def test_the_experiment_reads_the_worlds_validation_share(work, tmp_path):
    """The recognition experiment splits the synthetic N-Cars-like set by the share its
    manifest names (here changed to a half, so that the split differs from the default's)."""
    from tasks.__main__ import build_parser
    from tasks.experiments.generalisation.common import synthetic_root
    from tasks.experiments.generalisation.recognition import RecognitionExperiment

    src = synthetic_root("recognition", work, 0, tiny=True)
    assert json.loads((src / "manifest.json").read_text())["ncars_val_share"] == 0.25
    mine = tmp_path / "w" / src.name
    shutil.copytree(src, mine)
    man = json.loads((mine / "manifest.json").read_text())
    man["ncars_val_share"] = 0.5
    (mine / "manifest.json").write_text(json.dumps(man))
    args = build_parser().parse_args(["recognition", "train", "--dataset", "ncars", "--preset", "tiny", "--work", str(tmp_path / "w"),
                                      "--out", str(tmp_path / "r")])
    exp = RecognitionExperiment(args)
    per_class = len(list((mine / "ncars" / "n-cars_train" / "cars").glob("*.dat")))
    assert len(exp.splits["val"]) == 2 * (per_class // 2)
    assert len(exp.splits["train"]) + len(exp.splits["val"]) == 2 * per_class
