"""ep2t as a third party's dependency: imports, inject, EventCollate, errors and warnings."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader

import ep2t
from ep2t import EP2T, EP2TConfig, EStatistic, EventBatch, EventCollate, count_image
from tests.conftest import flip_a_weight_byte, random_sample, tonic_sample

REPO = Path(__file__).resolve().parents[2]


def _clean_env():
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONSTARTUP")}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def _small_ep2t():
    return EP2T(EP2TConfig(centres=(3, 3, 2), k=4, la_channels=(4, 8), fp_channels=(8,), head_hidden=8, feature_dim=8))


# --------------------------------------------------------------------------------------
# the package as installed
# --------------------------------------------------------------------------------------
def test_import_pulls_torch_and_numpy_only(tmp_path):
    # measured against what torch itself loads (torch imports tqdm when it is installed)
    code = ("import sys, torch; before = set(sys.modules); import ep2t, ep2t.transforms; "
            "heavy = {'tonic', 'h5py', 'torchvision', 'scipy', 'matplotlib', 'tqdm', 'skimage', 'lpips', 'tasks', 'adapters'}; "
            "print(sorted(heavy & {m.split('.')[0] for m in set(sys.modules) - before}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_clean_env(), capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_research_packages_not_importable_outside_the_repository(tmp_path):
    code = "import importlib.util as u; print(u.find_spec('tasks'), u.find_spec('adapters'))"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_clean_env(), capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["None", "None"], out.stdout


def test_third_party_script_outside_the_repository(tmp_path):
    """The README's third-party path: tonic-style arrays, EventCollate, ep2t.inject on resnet18."""
    pytest.importorskip("torchvision")
    script = shutil.copy(REPO / "examples" / "resnet18_with_ep2t.py", tmp_path / "user_script.py")
    out = subprocess.run([sys.executable, script], cwd=tmp_path, env=_clean_env(), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = dict(line.split(":", 1) for line in out.stdout.strip().splitlines())
    assert lines["step 1"].endswith("largest EP2T gradient 0")   # zero-initialised input weights
    assert float(lines["step 2"].rsplit(" ", 1)[1]) > 0            # EP2T trains from step 2 on


def test_wheel_holds_ep2t_only(tmp_path):
    """``pip wheel .``: top-level package ep2t only; required dependencies torch and numpy only."""
    pytest.importorskip("setuptools")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
                        str(REPO)], capture_output=True, text=True, env=_clean_env(), cwd=tmp_path)
    if r.returncode != 0:
        pytest.skip(f"could not build a wheel here: {r.stderr[-300:]}")
    wheel = next(tmp_path.glob("ep2t-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")} == {"ep2t"}
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("/METADATA"))).decode()
    required = [ln.split(":", 1)[1].split(";")[0].strip() for ln in meta.splitlines()
                if ln.startswith("Requires-Dist:") and "extra ==" not in ln]
    assert sorted(r.split(">")[0].split("=")[0].split("<")[0].strip() for r in required) == ["numpy", "torch"]


def test_transforms_reachable_from_the_package():
    assert ep2t.transforms.ToEStatistic is not None and ep2t.transforms.ToSplitVoxelGrid is not None


# --------------------------------------------------------------------------------------
# ep2t.inject
# --------------------------------------------------------------------------------------
def test_inject_resnet18_identical_at_init_and_first_conv_default():
    tv = pytest.importorskip("torchvision")
    net = tv.models.resnet18(num_classes=3)
    net.conv1 = nn.Conv2d(2, 64, 7, 2, 3, bias=False)
    ref = tv.models.resnet18(num_classes=3)
    ref.conv1 = nn.Conv2d(2, 64, 7, 2, 3, bias=False)
    ref.load_state_dict(net.state_dict())
    ref.eval()
    layer = _small_ep2t()
    model = ep2t.inject(net, layer).eval()
    assert model.input_conv == "conv1" and net.conv1.in_channels == 2 + layer.out_channels
    b = EventBatch.from_samples([random_sample(np.random.default_rng(0), 300, 32, 32)], 32, 32)
    native = count_image(b)
    with torch.no_grad():
        torch.testing.assert_close(model(native, b), ref(native), rtol=0, atol=0)


def test_inject_explicit_path_baseline_and_errors():
    class Two(nn.Module):
        def __init__(self):
            super().__init__()
            self.pre = nn.Conv2d(3, 3, 1)   # not the input conv: the path says which is
            self.body = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), nn.ReLU())

        def forward(self, x):
            return self.body(x)

    layer = _small_ep2t()
    m = ep2t.inject(Two(), layer, input_conv="body.0")
    assert m.backbone.body[0].in_channels == 2 + layer.out_channels and m.backbone.pre.in_channels == 3
    base = ep2t.inject(Two(), None, input_conv="body.0")   # the A/B baseline: same names, no EP2T
    assert base.backbone.body[0].in_channels == 2
    assert set(base.state_dict()) <= set(m.state_dict())
    with pytest.raises(ValueError, match="no such submodule"):
        ep2t.inject(Two(), layer, input_conv="body.7")
    with pytest.raises(TypeError, match="nn.Conv2d"):
        ep2t.inject(Two(), layer, input_conv="body.1")
    with pytest.raises(ValueError, match="no nn.Conv2d"):
        ep2t.inject(nn.Sequential(nn.Linear(2, 2)), layer)
    b = EventBatch.from_samples([random_sample(np.random.default_rng(0), 50, 8, 8)], 8, 8)
    with pytest.raises(ValueError, match="does not match the native input"):
        m(torch.zeros(1, 2, 9, 9), b)
    with pytest.raises(TypeError, match="EventBatch"):
        m(torch.zeros(1, 2, 8, 8), np.zeros((3, 4)))


# --------------------------------------------------------------------------------------
# EventCollate
# --------------------------------------------------------------------------------------
class _Pairs(torch.utils.data.Dataset):
    def __init__(self, kind):
        self.kind = kind

    def __len__(self):
        return 6

    def __getitem__(self, i):
        ev = tonic_sample(np.random.default_rng(i), 20 + 7 * i, 12, 16)
        if self.kind == "array":
            ev = np.stack([ev["t"], ev["x"], ev["y"], ev["p"]], 1)   # [N, 4] in "txyp" order
        return ev, {"label": i, "vec": torch.full((2,), float(i))}


@pytest.mark.parametrize("kind", ["structured", "array"])
def test_event_collate_in_a_dataloader_with_workers(kind):
    collate = EventCollate(12, 16, columns="txyp", time_unit="us")
    loader = DataLoader(_Pairs(kind), batch_size=3, num_workers=2, collate_fn=collate)
    got = list(loader)
    assert len(got) == 2
    for j, (batch, target) in enumerate(got):
        idx = range(3 * j, 3 * j + 3)
        want = EventBatch.from_tonic([tonic_sample(np.random.default_rng(i), 20 + 7 * i, 12, 16) for i in idx], (16, 12, 2))
        assert torch.equal(batch.events, want.events) and torch.equal(batch.mask, want.mask)
        assert target["label"].tolist() == list(idx) and target["vec"].shape == (3, 2)


def test_event_collate_bare_samples_max_events_and_errors():
    evs = [tonic_sample(np.random.default_rng(i), 10, 4, 4) for i in range(2)]
    b = EventCollate(4, 4, max_events=16)(evs)
    assert isinstance(b, EventBatch) and b.events.shape == (2, 16, 4) and int(b.lengths.sum()) == 20
    with pytest.raises(ValueError, match="max_events=5"):
        EventCollate(4, 4, max_events=5)(evs)
    with pytest.raises(ValueError, match="mix of"):
        EventCollate(4, 4)([(evs[0], 1), evs[1]])
    with pytest.raises(ValueError, match="empty list"):
        EventCollate(4, 4)([])
    with pytest.raises(ValueError, match="x outside"):
        EventCollate(3, 3)(evs)
    with pytest.raises(ValueError, match="permutation"):
        EventCollate(4, 4, columns="xyz")


def test_pin_memory_keeps_the_batch():
    b = EventBatch.from_samples([random_sample(np.random.default_rng(0), 30, 8, 8)], 8, 8)
    if not torch.cuda.is_available():
        pytest.skip("pinning needs an accelerator")
    p = b.pin_memory()
    assert p.events.is_pinned() and p.mask.is_pinned() and torch.equal(p.events, b.events)


# --------------------------------------------------------------------------------------
# messages that name the mistake and the fix
# --------------------------------------------------------------------------------------
def test_tensorisers_and_ep2t_refuse_raw_arrays():
    arr = random_sample(np.random.default_rng(0), 20, 8, 8)
    with pytest.raises(TypeError, match=r"EStatistic expects an ep2t.EventBatch, got numpy.ndarray.*from_array"):
        EStatistic()(arr)
    with pytest.raises(TypeError, match=r"count_image expects an ep2t.EventBatch.*from_tonic"):
        count_image(tonic_sample(np.random.default_rng(0), 5, 4, 4))
    with pytest.raises(TypeError, match="EP2T expects an ep2t.EventBatch"):
        _small_ep2t()(torch.as_tensor(arr))


def test_from_tonic_without_sensor_size_and_from_array_with_structured():
    ev = tonic_sample(np.random.default_rng(0), 5, 4, 4)
    with pytest.raises(ValueError, match=r"sensor_size is None.*NCALTECH101.*\(W, H, 2\)"):
        EventBatch.from_tonic(ev, None)
    with pytest.raises(ValueError, match=r"tonic's layout; use EventBatch.from_tonic"):
        EventBatch.from_array(ev, 4, 4)


def test_unit_mistakes_warn():
    ev = tonic_sample(np.random.default_rng(0), 50, 4, 4)
    arr = np.stack([ev["x"], ev["y"], ev["t"], ev["p"]], 1)   # int64 microseconds
    with pytest.warns(UserWarning, match=r"span \d+ with time_unit='s'.*time_unit='us'"):
        EventBatch.from_array(arr, 4, 4)
    secs = ev.astype([("x", np.int16), ("y", np.int16), ("t", np.float64), ("p", np.int8)])
    secs["t"] = ev["t"] * 1e-6                               # float seconds given to a "us" reader
    with pytest.warns(UserWarning, match=r"float timestamps span only .* us.*time_unit='s'"):
        EventBatch.from_tonic(secs, (4, 4, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                        # the right units: silent
        EventBatch.from_array(arr, 4, 4, time_unit="us")
        EventBatch.from_tonic(secs, (4, 4, 2), time_unit="s")
        EventBatch.from_tonic(ev, (4, 4, 2))


def test_the_config_is_frozen_and_names_bad_shapes():
    """A field changed after construction would not change the built model but would be saved:
    the config refuses the change; a malformed field names itself and the expected form."""
    import dataclasses

    import numpy as np

    cfg = ep2t.EP2TConfig(centres=(4, 4, 2), k=8)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.k = 32
    assert dataclasses.replace(cfg, k=4).k == 4 and cfg.k == 8  # a changed copy is the way
    assert ep2t.EP2TConfig(centres=(np.int64(4), 4, 2)).centres == (4, 4, 2)
    for bad, match in ((dict(centres=(8, 8)), r"centres must be 3 positive ints \(nx, ny, nt\)"),
                       (dict(k=0), "k must be a positive int"), (dict(la_channels=()), "la_channels must be positive ints"),
                       (dict(centre_margin=(0.1,)), "centre_margin must be None or three floats")):
        with pytest.raises(ValueError, match=match):
            ep2t.EP2TConfig(**bad)


def test_event_collate_takes_any_tuple_dicts_transform_outputs_and_sensor_size():
    from ep2t.transforms import ToEventBatch

    evs = [tonic_sample(np.random.default_rng(i), 10 + i, 4, 6) for i in range(3)]
    want = EventBatch.from_tonic(evs, (6, 4, 2))
    collate = EventCollate(sensor_size=(6, 4, 2))  # tonic's (W, H, P)
    batch, label, meta = collate([(e, i, {"name": f"s{i}"}) for i, e in enumerate(evs)])
    assert torch.equal(batch.events, want.events) and label.tolist() == [0, 1, 2] and meta["name"] == ["s0", "s1", "s2"]
    out = collate([{"events": e, "label": i} for i, e in enumerate(evs)])
    assert torch.equal(out["events"].events, want.events) and out["label"].tolist() == [0, 1, 2]
    to_batch = ToEventBatch((6, 4, 2), max_events=32)
    got, label = collate([(to_batch(e), i) for i, e in enumerate(evs)])  # a tonic transform's outputs
    assert torch.equal(got.events, want.events) and torch.equal(got.mask, want.mask)
    (single,) = collate([(e,) for e in evs[:1]])
    assert single.batch_size == 1
    with pytest.raises(ValueError, match="at 4x6; expected one sample at 5x6"):
        EventCollate(5, 6)([to_batch(evs[0])])
    with pytest.raises(ValueError, match="either height and width or sensor_size"):
        EventCollate(4, 6, sensor_size=(6, 4, 2))
    with pytest.raises(ValueError, match="same number of targets"):
        collate([(evs[0], 1), (evs[1], 1, 2)])


def test_event_collate_warns_on_float_seconds_in_microsecond_units_like_from_tonic():
    ev = tonic_sample(np.random.default_rng(0), 20, 4, 4)
    secs = np.stack([ev["x"], ev["y"], np.linspace(0.0, 0.05, 20), ev["p"]], 1)  # [N, 4], t in float seconds
    with pytest.warns(UserWarning, match="if they are seconds pass time_unit='s'"):
        EventCollate(4, 4)([secs])  # the default unit is tonic's microseconds
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        EventCollate(4, 4, time_unit="s")([secs])


def test_ep2t_trains_on_a_batch_of_empty_samples():
    """No event at all in the batch: a zero grid, and backward() gives zero gradients (no error)."""
    model = ep2t.EP2T(ep2t.EP2TConfig(centres=(3, 3, 2), k=4))
    empty = EventBatch(torch.zeros(2, 0, 4), torch.zeros(2, 0, dtype=torch.bool), 16, 16)
    out = model(empty)
    assert out.shape == (2, model.out_channels, 16, 16) and not out.detach().any()
    out.sum().backward()
    assert all(p.grad is not None and not p.grad.any() for p in model.parameters())


def test_named_presets():
    paper, fast = ep2t.EP2TConfig.paper(), ep2t.EP2TConfig.fast()
    assert paper == ep2t.EP2TConfig() and paper.centres == (30, 30, 5) and paper.k == 64  # the default is the paper's
    assert fast.centres == (10, 10, 3) and fast.k == 16
    assert ep2t.EP2TConfig.fast(k=8).k == 8 and ep2t.EP2TConfig.paper(fp_k=None).fp_k is None
    assert ep2t.EP2T(fast).out_channels == ep2t.EP2T(ep2t.EP2TConfig.fast()).out_channels


def test_a_flipped_byte_in_saved_weights_is_refused(tmp_path):
    model = ep2t.EP2T(ep2t.EP2TConfig(centres=(3, 3, 2), k=4))
    path = tmp_path / "ep2t.pt"
    model.save(path)
    assert ep2t.EP2T.load(path).config == model.config
    flip_a_weight_byte(path)
    with pytest.raises(ValueError, match="CRC mismatch"):
        ep2t.EP2T.load(path)
