"""``python -m tasks kernel-trace``: which torch operation gives other bits on this machine?

A registration row trains bit for bit the same on one kind of machine; on two kinds it does
only when the kernels are pinned (``tasks.runtime.isa``), and a library or torch build that picks its
kernels by other rules can break that again. To find the operation responsible, this command runs one training step of a registration row (LCD at the
quick profile: forward, LCD loss, backward, one Adam update) on inputs drawn from integers only
(``numpy.random.default_rng``'s integers, scaled: no transcendental function, so they are the
same bits everywhere) and records every ATen operation the step dispatches, with a SHA-1 of
each output tensor. Allocations (``empty`` and the like) and views of them while the allocated
tensor lives (a slice about to be written) hold whatever the memory held: they are recorded as
``uninitialised``, and the operations that write and read them are hashed.

Two machines' traces (``--out``) compared with ``--compare`` name the first operation whose
output differs. Every earlier output (and every parameter, hashed first) was equal, so that
operation's inputs were equal on both machines and its kernel is the one that depends on the
machine. A row that reproduces across machines (``--rep estat``) is the control.

    python -m tasks kernel-trace --rep ep2t --out runs/trace-ep2t.json
    python -m tasks kernel-trace --rep ep2t --compare other-machine/trace-ep2t.json
    python -m tasks kernel-trace --rep ep2t --compare tasks/repro/reference/kernel-trace-ep2t.json.gz

``tasks/repro/reference/`` holds the traces of the rows ``ep2t``, ``ep2t_wo_tr`` and ``estat``, kernels
pinned to AVX2, torch 2.14.1, one thread; their ``meta`` records the machine and a digest of the
source files the step runs (``code_digest``). What the comparisons between machines and kernel
sets found is in ``docs/reproducibility.md``.

The trace uses ``torch.utils._python_dispatch.TorchDispatchMode``, a private torch API that the
operator-level tooling of torch itself is built on; it sees the backward pass's operations too.
"""
from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import os
import platform
import sys
import weakref
from typing import Dict, List, Optional

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

__all__ = ["trace_step", "compare", "save", "load", "add_parser"]

_ALLOCATIONS = {"empty", "new_empty", "empty_like", "empty_strided", "new_empty_strided"}
_OWN = (os.sep + "ep2t" + os.sep, os.sep + "adapters" + os.sep, os.sep + "tasks" + os.sep)


# the source files the traced step runs: the layer and the adapters whole, and of tasks/ the
# LCD row's model, its inputs and profile, the batch builder and the engine's seeding helpers
# (not the experiment runner or the reports: editing those keeps the digest)
STEP_SOURCES = ("ep2t", "adapters", "tasks/core/seeding.py", "tasks/core/geometry.py", "tasks/experiments/registration/lcd.py",
                "tasks/experiments/registration/inputs.py", "tasks/experiments/registration/profile.py", "tasks/data/e2p.py",
                "tasks/core/engine.py")


def code_digest() -> str:
    """SHA-1 (12 hex digits) of :data:`STEP_SOURCES` and the step's definition here. Two traces
    with the same digest ran the same sequence of operations; another digest (a changed model)
    gives another sequence."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    files = []
    for entry in STEP_SOURCES:
        path = os.path.join(root, *entry.split("/"))
        if os.path.isdir(path):
            files += [f"{entry}/{n}" for n in sorted(os.listdir(path)) if n.endswith(".py")]
        else:
            files.append(entry)
    h = hashlib.sha1()
    for rel in files:
        with open(os.path.join(root, *rel.split("/")), "rb") as f:
            h.update(f"{rel}\n".encode() + f.read())
    import inspect

    for fn in (_inputs, trace_step):  # the step's definition here (not this module's docs)
        h.update(inspect.getsource(fn).encode())
    return h.hexdigest()[:12]


def machine() -> Dict:
    """The CPU as Linux reports it: model name, whether it has AVX-512 (``tasks.runtime.isa``'s flag
    reader), and the cache sizes (kernels may choose their blocking from them); empty fields
    elsewhere."""
    from tasks.runtime import isa

    flags = isa.cpu_flags()
    out: Dict = {"model": platform.processor() or platform.machine(),
                 "avx512f": None if flags is None else "avx512f" in flags, "caches": {}}
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), None)
        out["model"] = model or out["model"]
        base = "/sys/devices/system/cpu/cpu0/cache"
        for d in sorted(os.listdir(base)):
            with open(f"{base}/{d}/level") as f1, open(f"{base}/{d}/type") as f2, open(f"{base}/{d}/size") as f3:
                out["caches"][f"L{f1.read().strip()}{f2.read().strip()[0].lower()}"] = f3.read().strip()
    except OSError:
        pass
    return out


def tensor_digest(t: torch.Tensor) -> str:
    """First 16 hex digits of the SHA-1 of ``t``'s values (row-major bytes; dtype and shape
    are recorded beside it)."""
    flat = t.detach().cpu().contiguous().reshape(-1)
    if flat.dtype == torch.bool:
        flat = flat.to(torch.uint8)
    return hashlib.sha1(flat.view(torch.uint8).numpy().tobytes()).hexdigest()[:16]


def _call_site() -> str:
    """The innermost frame of this project's code that issued the operation (``""`` for the
    backward pass of a built-in operation, which autograd runs from C++)."""
    fr = sys._getframe(2)  # skip this function and __torch_dispatch__
    while fr is not None:
        name = fr.f_code.co_filename
        if any(s in name for s in _OWN) and not name.endswith("kernel_trace.py"):
            return f"{name.rsplit(os.sep, 2)[-2]}/{os.path.basename(name)}:{fr.f_lineno}"
        fr = fr.f_back
    return ""


class _Recorder(TorchDispatchMode):
    """Appends ``{"op", "shapes", "dtype", "digests", "site"}`` for every dispatched operation
    with tensor outputs (inside ``__torch_dispatch__`` the mode is off, so hashing is not traced)."""

    def __init__(self) -> None:
        super().__init__()
        self.records: List[Dict] = []
        # storages of live allocations (data pointer -> the allocated tensor, weakly)
        self.allocated: Dict[int, "weakref.ref"] = {}

    def _of_allocation(self, t: torch.Tensor) -> bool:
        ref = self.allocated.get(t.untyped_storage().data_ptr())
        return ref is not None and ref() is not None

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        leaves = [t for t in tree_leaves(out) if isinstance(t, torch.Tensor)]
        if leaves:
            name = func.overloadpacket.__name__
            # an allocation's values are whatever the memory held: recorded, not hashed; so is a
            # view of one (a slice about to be written: ``out[:, s:e] = ...``) while the
            # allocated tensor lives; the operations that write and read it are hashed
            uninitialised = name in _ALLOCATIONS
            if uninitialised:
                for t in leaves:
                    self.allocated[t.untyped_storage().data_ptr()] = weakref.ref(t)
            view = _is_view(func)
            self.records.append({"op": name + "." + func._overloadname,
                                 "shapes": [list(t.shape) for t in leaves], "dtype": str(leaves[0].dtype),
                                 "digests": ["uninitialised" if uninitialised or (view and self._of_allocation(t)) else tensor_digest(t)
                                             for t in leaves],
                                 "site": _call_site()})
        return out


def _is_view(func) -> bool:
    """The operation returns aliases of its inputs without writing them (slice, view, ...)."""
    rets = func._schema.returns
    return bool(rets) and all(r.alias_info is not None and not r.alias_info.is_write for r in rets)


def _inputs(batch: int, events: int, size: int, points: int, seed: int = 0) -> Dict:
    """An LCD batch of integer-derived values: ``events``/``events_full`` (``EventBatch`` on a
    ``size`` x ``size`` sensor, t in [0, 50) ms sorted, polarity {0, 1}), ``frame`` [B, 1, size,
    size] and ``points_n`` [B, points, 3] in [-1, 1]."""
    from tasks.data.e2p import e2p_events

    rng = np.random.default_rng(seed)
    windows = []
    for _ in range(batch):
        ev = np.stack([rng.integers(0, size, events), rng.integers(0, size, events),
                       np.sort(rng.integers(0, 50_000, events)) / 1e6, rng.integers(0, 2, events)], 1)
        windows.append(ev.astype(np.float64))
    ev = e2p_events(windows, (size, size))
    frame = torch.from_numpy(rng.integers(0, 256, (batch, 1, size, size)).astype(np.float32) / 255)
    pts = torch.from_numpy(rng.integers(-1000, 1001, (batch, points, 3)).astype(np.float32) / 1000)
    return {"events": ev, "events_full": ev, "frame": frame, "points_n": pts}


def trace_step(rep: str = "ep2t", batch: int = 8, events: int = 1024, seed: int = 0) -> Dict:
    """Trace one LCD training step of row ``rep`` at the quick profile (``batch`` windows of
    ``events`` events on its 64-pixel grid). Returns ``{"meta", "params", "records"}``:
    ``params`` the initial parameters' digests by name, ``records`` one per operation."""
    from adapters.lcd import lcd_loss

    from tasks.runtime import isa
    from tasks.experiments.registration.lcd import LCDModel
    from tasks.experiments.registration.profile import Profile

    prof = Profile.get("quick")
    model = LCDModel(rep, prof, seed=seed).train()
    params = {n: tensor_digest(p) for n, p in model.named_parameters()}
    b = _inputs(batch, events, prof.grid, prof.points, seed)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=prof.lr)
    rec = _Recorder()
    with rec:
        d2, rec2, tgt2, d3, rec3 = model(b)
        loss = lcd_loss(d2, d3, rec2, tgt2, rec3, b["points_n"])["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    meta = {"rep": rep, "batch": batch, "events": events, "seed": seed, "code": code_digest(), "torch": torch.__version__,
            "numpy": np.__version__, "threads": torch.get_num_threads(), "cpu": isa.state(),
            "machine": machine(), "loss": float(loss.detach())}
    return {"meta": meta, "params": params, "records": rec.records}


def compare(a: Dict, b: Dict) -> Dict:
    """The first difference between two traces: ``{"kind": "same" | "params" | "sequence" |
    "values", "index", "a", "b", "differing"}``. ``params``: an initial parameter differs
    (``index`` is its name); ``sequence``: the operations themselves differ at ``index`` (other
    code paths); ``values``: the first operation whose output digests differ; ``differing``
    counts the records whose digests differ."""
    for name in sorted(set(a["params"]) | set(b["params"])):
        if a["params"].get(name) != b["params"].get(name):
            return {"kind": "params", "index": name, "a": a["params"].get(name), "b": b["params"].get(name), "differing": 0}
    ra, rb = a["records"], b["records"]
    differing = sum(x["digests"] != y["digests"] for x, y in zip(ra, rb))
    for i, (x, y) in enumerate(zip(ra, rb)):
        if (x["op"], x["shapes"]) != (y["op"], y["shapes"]):
            return {"kind": "sequence", "index": i, "a": x, "b": y, "differing": differing}
        if x["digests"] != y["digests"]:
            return {"kind": "values", "index": i, "a": x, "b": y, "differing": differing}
    if len(ra) != len(rb):
        i = min(len(ra), len(rb))
        return {"kind": "sequence", "index": i, "a": ra[i] if i < len(ra) else None,
                "b": rb[i] if i < len(rb) else None, "differing": differing}
    return {"kind": "same", "index": None, "a": None, "b": None, "differing": 0}


def save(trace: Dict, path: str) -> None:
    """Write a trace as JSON (gzip-compressed when ``path`` ends in ``.gz``), atomically."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with (gzip.open(tmp, "wt") if path.endswith(".gz") else open(tmp, "w")) as f:
        json.dump(trace, f, separators=(",", ":"))
    os.replace(tmp, path)


def load(path: str) -> Dict:
    """A trace written by :func:`save`; a missing or unreadable file names itself."""
    try:
        with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
            trace = json.load(f)
    except (OSError, EOFError, ValueError) as e:
        raise SystemExit(f"cannot read the trace {path}: {e}; write one with python -m tasks kernel-trace --out FILE")
    if not {"meta", "params", "records"} <= set(trace):
        raise SystemExit(f"{path} is not a kernel trace (keys {sorted(trace)[:5]}); write one with --out")
    return trace


def _describe(r: Optional[Dict]) -> str:
    if r is None:
        return "(no operation)"
    return f"{r['op']} {r['shapes']} {r['dtype']} at {r['site'] or '(backward of a built-in)'}"


def run(args: argparse.Namespace) -> Dict:
    from tasks.runtime import isa
    from tasks.runtime.parallel import pinned_threads

    with pinned_threads(args.threads):  # a row trains on one thread (RegistrationExperiment.variant_threads)
        tr = trace_step(args.rep, args.batch, args.events, args.seed)
    recs = tr["records"]
    whole = hashlib.sha1("".join(d for r in recs for d in r["digests"]).encode()).hexdigest()[:12]
    print(f"{args.rep}: one LCD training step, {len(recs)} operations, {len(tr['params'])} parameter tensors; "
          f"trace digest {whole}; loss {tr['meta']['loss']:.9g}; {isa.describe(tr['meta']['cpu'])}, {args.threads} thread(s)")
    if args.out:
        save(tr, args.out)
        print(f"written: {args.out}")
    if args.compare:
        other = load(args.compare)
        if other["meta"].get("code") != tr["meta"]["code"]:
            print(f"note: {args.compare} was traced from other source files (code digest {other['meta'].get('code')}, "
                  f"here {tr['meta']['code']}): a changed model gives another sequence of operations")
        if other["meta"].get("torch") != tr["meta"]["torch"]:
            print(f"note: {args.compare} was traced with torch {other['meta'].get('torch')}, this is {tr['meta']['torch']}: "
                  "other kernels are expected")
        if {k: other["meta"].get(k) for k in ("rep", "batch", "events", "seed")} != \
                {k: tr["meta"][k] for k in ("rep", "batch", "events", "seed")}:
            raise SystemExit(f"{args.compare} traced another step ({other['meta']}); rerun with its --rep, --batch, --events, --seed")
        print(f"here: {tr['meta']['machine']}, {isa.describe(tr['meta']['cpu'])}; "
              f"there: {other['meta'].get('machine')}, {isa.describe(other['meta']['cpu'])}")
        c = compare(tr, other)
        if c["kind"] == "same":
            print(f"same bits as {args.compare} in every operation")
        elif c["kind"] == "params":
            print(f"the initial parameter {c['index']} differs from {args.compare}'s: the step is not comparable")
        else:
            what = "output differs" if c["kind"] == "values" else "operation differs (another code path)"
            print(f"first {what} at operation {c['index']} of {len(recs)}: here {_describe(c['a'])}; "
                  f"there {_describe(c['b'])}; {c['differing']} operations' outputs differ in all")
            for j in range(max(0, c["index"] - 3), c["index"]):
                print(f"  before it, {j}: {_describe(recs[j])} (equal)")
        tr["comparison"] = c
    return tr


def add_parser(sub) -> None:
    p = sub.add_parser("kernel-trace", help="SHA-1 of every torch operation's output in one registration training step; "
                                            "--compare names the first one that differs from another machine's trace")
    p.add_argument("--rep", default="ep2t", choices=["gray", "estat", "ep2t", "ep2t_wo_tr"])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--events", type=int, default=1024, help="events per window (the quick profile's EP2T subset)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (a registration row trains on 1)")
    p.add_argument("--out", default=None, help="write the trace (JSON) here")
    p.add_argument("--compare", default=None, help="a trace written by --out on another machine")
    p.set_defaults(fn=run)
