"""The training steps of ``python -m tasks reconstruction`` (one batch each, on the runner's
step context ``ctx``), and BTEB stage 1's validation loss. ``cfg`` is the experiment's
:class:`tasks.experiments.generalisation.reconstruction.ReconConfig`."""
from __future__ import annotations

import functools
from typing import Dict

import torch
from torch import nn

from tasks.data.recon_windows import ReconWindows, collate

__all__ = ["FLOW_VAL_SEED", "bteb_flow_step", "cgan_step", "flow_validation_loss", "make_bteb_recon_step", "make_cgan_step"]

# the dequantisation draw of the stage-1 validation loss: every epoch is scored on the same jitter
FLOW_VAL_SEED = 20231


def make_cgan_step(cfg):
    """The pix2pix step: the discriminator, then the generator (adversarial + ``cfg.l1_weight`` x L1)."""
    return functools.partial(cgan_step, l1_weight=cfg.l1_weight)


def cgan_step(ctx, b, *, l1_weight: float) -> Dict[str, float]:
    from adapters.cgan import discriminator_loss, generator_loss

    net, disc = ctx.models["net"], ctx.models["disc"]
    ev, sub, target = b["events"][0], b["ep2t_events"][0], b["frames"][:, 0]
    with ctx.autocast():
        fake = net(ev, ep2t_events=sub).float()
    cond = (net.module if hasattr(net, "module") else net).native(ev)
    with ctx.autocast():
        d_real, d_fake = disc(torch.cat([target, fake.detach()]), torch.cat([cond, cond])).float().chunk(2)
    ld = discriminator_loss(d_real, d_fake)
    ctx.backward_step(ld, "disc")
    with ctx.autocast():
        d_g = disc(fake, cond).float()
    lg = generator_loss(d_g, fake, target, l1_weight)
    ctx.backward_step(lg, "net")
    return {"loss_g": lg.item(), "loss_d": ld.item()}


def bteb_flow_step(ctx, b, *, smooth_weight: float, normalise: str = "active") -> Dict[str, float]:
    """BTEB stage 1: the flow network by contrast maximisation (``adapters.bteb.contrast_loss``)."""
    from adapters.bteb import contrast_loss

    ev = b["events"][0]
    with ctx.autocast():
        flow = ctx.models["flow"](ev)[-1].float()
    loss = contrast_loss(flow, ev, smooth_weight=smooth_weight, normalise=normalise)
    ctx.backward_step(loss, "flow")
    return {"loss_cm": loss.item()}


@torch.no_grad()
def flow_validation_loss(flow: nn.Module, ds: ReconWindows, cfg, device) -> float:
    """BTEB stage 1's loss (contrast, normalised by ``cfg.flow_loss_norm``, + ``cfg.flow_smooth_weight``
    x smoothness) averaged over the
    windows of ``ds`` (batches of ``cfg.batch``), with one fixed dequantisation draw
    (``FLOW_VAL_SEED``) so that epochs are compared on the same jitter; torch's global RNG,
    which training draws from, is left as it was."""
    from adapters.bteb import contrast_loss

    total, n = 0.0, 0
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(FLOW_VAL_SEED)
        for s in range(0, len(ds), cfg.batch):
            ev = collate([ds[i] for i in range(s, min(s + cfg.batch, len(ds)))])["events"][0].to(device)
            k = ev.x.shape[0]
            total += k * float(contrast_loss(flow(ev)[-1].float(), ev, smooth_weight=cfg.flow_smooth_weight, normalise=cfg.flow_loss_norm))
            n += k
    return total / max(n, 1)


def make_bteb_recon_step(models: Dict[str, nn.Module], cfg):
    from adapters.bteb import reconstruction_loss

    def step(ctx, b) -> Dict[str, float]:
        flownet = models["flow"].to(ctx.device).eval()
        net = ctx.models["net"]
        recs, flows, state = [], [], None
        for ev, sub, fev in zip(b["events"], b["ep2t_events"], b["flow_events"]):
            with torch.no_grad():  # the flow over flow_span intervals, per interval
                flows.append(flownet(fev)[-1].float() / cfg.flow_span)
            with ctx.autocast():
                rec, state = net(ev, state, ep2t_events=sub)
            recs.append(rec.float())
        loss = reconstruction_loss(recs, flows, b["events"], contrast=cfg.contrast, tv_weight=cfg.tv_weight, photometric=cfg.photometric)
        ctx.backward_step(loss, "net")
        return {"loss_rec": loss.item()}

    return step
