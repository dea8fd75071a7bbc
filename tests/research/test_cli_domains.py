"""Numeric flags have domains checked when the command line is parsed: one line, before any work."""
from __future__ import annotations

import pytest

from tasks.__main__ import build_parser

CASES = [
    (["registration", "--epochs", "-1"], "--epochs: -1 is below 1"),
    (["registration", "--epochs", "0"], "--epochs: 0 is below 1"),
    (["registration", "--workers", "0"], "--workers: 0 is below 1"),
    (["registration", "--min-oracle", "2"], "--min-oracle: 2 is outside [0, 1]"),
    (["registration", "--world-seed", "-5"], "--seed/--world-seed: -5 is negative"),
    (["flow", "train", "--batch", "0"], "--batch: 0 is below 1"),
    (["flow", "train", "--batch", "a"], "--batch: 'a' is not an integer"),
    (["reconstruction", "train", "--ckpt-every", "-1"], "--ckpt-every: -1 is negative"),
    (["recognition", "train", "--world-seed", "-1"], "--world-seed: -1 is negative"),
    (["synth", "--preset", "e2p", "--out", "x", "--duration", "0"], "--duration: 0 is not above 0"),
    (["e2p-build", "--data", "d", "--out", "o", "--fen", "0"], "--fen: 0 is below 1"),
    (["e2p-build", "--data", "d", "--out", "o", "--crop", "0"], "--crop: 0 is below 1"),
    (["e2p-build", "--data", "d", "--out", "o", "--voxel", "-1"], "--voxel: -1 is not above 0"),
    (["e2p-build", "--data", "d", "--out", "o", "--points", "0"], "--points: 0 is below 1"),
    (["e2p-build", "--data", "d", "--out", "o", "--refractory-ms", "-1"], "--refractory-ms: -1 is negative"),
    (["e2p-build", "--data", "d", "--out", "o", "--workers", "-1"], "--workers: -1 is negative"),
    (["e2p-build", "--data", "d", "--out", "o", "--voxel", "nan"], "--voxel: 'nan' is not finite"),
]


@pytest.mark.parametrize("argv,message", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_a_bad_value_stops_the_parser(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_good_values_parse():
    args = build_parser().parse_args(["registration", "--epochs", "3", "--min-oracle", "0.5", "--world-seed", "0"])
    assert (args.epochs, args.min_oracle, args.seed) == (3, 0.5, 0)


def test_config_overrides_keep_their_fields_types_and_domains():
    import dataclasses

    from tasks.core.argtypes import check_override

    @dataclasses.dataclass
    class Cfg:
        batch: int = 8
        max_steps: int = 0
        lr: float = 1e-3
        name: str = "x"
        sizes: tuple = (1, 2)

    cfg = Cfg()
    for k, v in (("batch", 4), ("max_steps", 0), ("lr", 1), ("lr", 0.5), ("name", "y"), ("sizes", [3])):
        check_override(k, getattr(cfg, k), v)
    for k, v, match in (("batch", 0, "expected a positive integer"), ("batch", "a", r"'a' \(str\); expected an int"),
                        ("batch", True, r"True \(bool\); expected an int"), ("batch", 2.5, r"2.5 \(number\); expected an int"),
                        ("lr", "fast", "expected a number"), ("sizes", 3, "expected a list"),
                        ("lr", float("nan"), "expected a finite number")):
        with pytest.raises(SystemExit, match=match):
            check_override(k, getattr(cfg, k), v)


def test_a_bad_input_is_one_line_unless_debug(tmp_path, capsys):
    from tasks.__main__ import cli

    bad = tmp_path / "cfg.json"
    bad.write_text('{"crop": 64, "max_steps": 1}')  # a crop larger than the tiny preset's frames: found after loading
    argv = ["flow", "train", "--preset", "tiny", "--no-ep2t", "--config", str(bad), "--work", str(tmp_path / "w"),
            "--out", str(tmp_path / "o")]
    assert cli(argv) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith("python -m tasks: error: crop 64 is larger than") and last.endswith("(--debug shows where)")
    assert "Traceback" not in err
    with pytest.raises(ValueError, match="larger than"):
        cli(argv + ["--debug"])
