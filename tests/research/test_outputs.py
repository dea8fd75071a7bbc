"""Outputs only where asked: e2p-build's split names, --out against --data, foreign manifests."""
from __future__ import annotations

import json

import pytest

from tasks.data.cli import check_out, parse_splits


def test_split_names_must_be_plain_names():
    assert parse_splits(["train=a,b", "test=c"]) == {"train": ["a", "b"], "test": ["c"]}
    for bad in ("../../esc=a", "=seq", ".hidden=a", "a/b=c", "x..y=a"):
        with pytest.raises(SystemExit, match="must be a plain file name"):
            parse_splits([bad])
    with pytest.raises(SystemExit, match="names no sequence"):
        parse_splits(["train="])
    with pytest.raises(SystemExit, match="expected NAME=seq1,seq2"):
        parse_splits(["train"])


def test_out_may_not_be_or_lie_in_the_dataset_nor_rewrite_a_foreign_manifest(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.json").write_text(json.dumps({"sequences": {"s": {"sha1": "x"}}}))  # the dataset's own
    for out in (data, data / "cache", tmp_path):
        with pytest.raises(SystemExit, match="overlap"):
            check_out(data, out)
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({"something": "else"}))
    with pytest.raises(SystemExit, match="not a manifest that e2p-build wrote"):
        check_out(data, other)
    (other / "manifest.json").write_text(json.dumps({"build_id": "abc", "splits": {}}))  # a build of ours: rebuilt
    check_out(data, other)
    check_out(data, tmp_path / "new")
