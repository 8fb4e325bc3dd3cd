"""Losses (UPSTREAM_SPEC D.1, D.2): pure functions of (outputs, frame).

Shape letters: B batch, N agents, K modes, F future steps, G frames.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pmcore.trainspec import LOSS_PARTS, frames_trained, streams_on

from .model import to_tensors

__all__ = ["best_mode", "frame_loss", "clip_loss", "others_count"]


def best_mode(y_hat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """argmin_k sum_t ||y_hat[:, k, t] - y[:, t]||_2 (ADE-based): (B, K, F, 2), (B, F, 2) -> (B,)."""
    return torch.linalg.vector_norm(y_hat - y[:, None], dim=-1).sum(-1).argmin(-1)


def others_count(frame: dict) -> torch.Tensor:
    """Number of (other agent, future step) pairs with a target: target_valid[:, 1:].sum()."""
    return to_tensors({"t": frame["target_valid"]})["t"][:, 1:].sum()


def frame_loss(outputs: dict, frame: dict, cfg=None, others_denominator=None):
    """reg + cls + others for one frame -> (loss, parts), parts keyed by
    pmcore.trainspec.LOSS_PARTS ("reg_loss", "cls_loss", "others_reg_loss").

    reg: SmoothL1 (beta 1) of the best mode vs the focal target, mean over B*F*2.
    cls: cross-entropy of the pi logits against the best mode.
    others: SmoothL1 over the valid targets of the other agents, mean over the selected
      elements; `others_denominator` overrides the number of selected (agent, step) pairs
      (data parallelism passes the global count / world size, so that the gradient averaged
      over processes equals the single-process one). With no valid pair the term is 0.
    """
    y_hat, pi = outputs["y_hat"], outputs["pi"]
    f = to_tensors({k: frame[k] for k in ("target", "target_valid")}, y_hat.device)
    target = f["target"].to(y_hat.dtype)                                     # (B, N, F, 2)
    y = target[:, 0]                                                         # (B, F, 2)
    best = best_mode(y_hat.detach(), y)                                      # (B,)
    pred = y_hat[torch.arange(y_hat.shape[0], device=y_hat.device), best]    # (B, F, 2)
    reg = F.smooth_l1_loss(pred, y, beta=1.0)
    cls = F.cross_entropy(pi, best)
    mask = f["target_valid"][:, 1:]                                          # (B, N-1, F)
    sl1 = F.smooth_l1_loss(outputs["y_hat_others"], target[:, 1:], beta=1.0,
                           reduction="none")                                 # (B, N-1, F, 2)
    denom = mask.sum() if others_denominator is None else others_denominator
    denom = torch.as_tensor(denom, device=sl1.device).to(sl1.dtype)
    others = (sl1 * mask[..., None]).sum() / (2 * torch.clamp(denom, min=1))
    return reg + cls + others, dict(zip(LOSS_PARTS, (reg, cls, others)))


def clip_loss(model, arrays: dict, cfg, others_denominators=None):
    """The clip loss of a (G, B, ...) batch (pmcore.trainspec: the G frames in order with the
    undetached memory for a stream model, the last frame alone without streams).

    Returns (loss, aux): aux = {"parts": {part: sum over the trained frames}, "frames": [one
    {"loss", *LOSS_PARTS} per trained frame], "outputs": the last frame's outputs} (pmjax's
    clip_loss returns the same structure).
    """
    G = cfg.data.num_frames
    run = frames_trained(G, streams_on(cfg.model.scene_stream, cfg.model.trajectory_stream))
    memory, total, frames, out = None, 0.0, [], None
    for g in run:
        fr = {k: v[g] for k, v in arrays.items()}
        out, memory = model(fr, memory, need_memory=g != run[-1])  # the last memory is unused
        den = None if others_denominators is None else others_denominators[g]
        loss, p = frame_loss(out, fr, cfg, den)
        total = total + loss
        frames.append({"loss": loss, **p})
    parts = {k: sum(f[k] for f in frames) for k in LOSS_PARTS}
    return total, {"parts": parts, "frames": frames, "outputs": out}
