"""PanguMotion: the whole network for one sub-scene (docs/ARCHITECTURE.md "Forward").

`model(frame, memory=None, taps=False) -> (outputs, new_memory)`. `frame` is the per-frame
dict of `pmcore.contract.frame` (numpy or torch). Shape letters: B batch, N agents, M lanes,
P lane points, T history, F future, K modes, D width, S = N + M tokens, H LLM hidden.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from pmcore.config import Config
from pmcore.llm_weights import resolve_llm_weights
from pmcore.masks import lane_bn_mask, last_lane_slot
from pmcore.online import StreamForecaster

from . import fast
from .agent_encoder import AgentEncoder
from .decoder import DensePredictor, MultimodalDecoder, PredictionHead
from .device import llm_autocast
from .init import init_weights
from .lane_encoder import LaneEncoder
from .layers import Block, Mlp
from .llm import LLMStack
from .stream import InteractionModule

__all__ = ["PanguMotion", "build_model", "to_tensors", "rotation", "Forecaster"]

INPUT_FIELDS = ("x_positions_diff", "x_velocity_diff", "x_angles", "x_valid", "x_key_valid",
                "x_centers", "x_type", "lane_positions", "lane_centers", "lane_angles",
                "lane_valid", "lane_key_valid", "origin", "theta", "timestamp")


def to_tensors(frame: dict, device=None) -> dict[str, torch.Tensor]:
    """Numeric arrays of a frame as torch tensors on `device` (strings are dropped)."""
    out = {}
    for k, v in frame.items():
        if isinstance(v, np.ndarray) and v.dtype.kind in "US":
            continue
        if isinstance(v, (str, list, tuple)):
            continue
        t = v if torch.is_tensor(v) else torch.from_numpy(np.ascontiguousarray(v))
        out[k] = t.to(device) if device is not None else t
    return out


def rotation(theta: torch.Tensor) -> torch.Tensor:
    """(B,) -> (B, 2, 2) R = [[cos, -sin], [sin, cos]]; local = (p - origin) @ R."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


class PanguMotion(nn.Module):
    """The module tree of docs/ARCHITECTURE.md. Build through `build_model` (init + weights)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        m, D = cfg.model, cfg.model.embed_dim
        F_ = cfg.data.future_steps
        self.hist_embed = AgentEncoder(m)
        self.lane_embed = LaneEncoder(m)
        self.pos_embed = Mlp(4, D, D)
        self.actor_type_embed = nn.Parameter(torch.zeros(m.num_actor_types, D))
        self.lane_type_embed = nn.Parameter(torch.zeros(1, 1, D))
        if m.scene_stream:
            self.scene_interact = InteractionModule(m)
        rates = np.linspace(0, m.drop_path, m.encoder_depth).tolist()
        self.blocks = nn.ModuleList(
            Block(D, m.num_heads, m.mlp_ratio, bias=m.attention_bias, drop=m.dropout,
                  attn_drop=m.attn_dropout, drop_path=rates[i], ln_eps=m.ln_eps)
            for i in range(m.encoder_depth))
        self.norm = nn.LayerNorm(D, eps=m.ln_eps)
        if cfg.llm.enabled:
            H = cfg.llm.hidden_size
            self.llm_in = nn.Linear(D, H, bias=False)
            self.llm = LLMStack(cfg.llm)
            self.llm_out = nn.Linear(H, D, bias=False)
            self.post_norm = nn.LayerNorm(D, eps=m.ln_eps)
        self.decoder = MultimodalDecoder(D, m.num_modes, F_)
        self.dense_predictor = DensePredictor(D, F_)
        if m.trajectory_stream:
            self.traj_interact = InteractionModule(m)
            self.traj_embed = Mlp(F_ * 2, D, D)
            self.stream_loc = PredictionHead(D, F_ * 2)
        self.llm_sha256 = ""

    def train(self, mode: bool = True):
        super().train(mode)
        if self.cfg.llm.enabled:
            self.llm.train(False)
        return self

    def frozen_parameters(self):
        return [p for p in self.parameters() if not p.requires_grad]

    def _lane_bn_rows(self, lane_key_valid: torch.Tensor) -> tuple[torch.Tensor, int]:
        """(counted (B*M,) bool, extra): the lane slots the BatchNorm statistics count
        (pmcore.masks.lane_bn_mask) and the number of all-zero lanes to add to them.

        Under synchronised BatchNorm in training (DDP, `BatchNorm.sync`) the rule is the whole
        global batch's: the frame's maximum of lanes is all-reduced over the processes, and a
        process whose batch is padded to fewer slots than that counts the missing slots of each
        of its scenes as all-zero lanes (`extra`), the rows a single process would count."""
        import torch.distributed as dist

        rule = self.cfg.model.lane_bn_rows
        norm = self.lane_embed.first_conv.norm
        B, M = lane_key_valid.shape
        synced = (rule == "upstream" and self.training and norm.sync and dist.is_available()
                  and dist.is_initialized())
        if not synced:
            return lane_bn_mask(lane_key_valid, rule).reshape(B * M), 0
        last = last_lane_slot(lane_key_valid).reshape(1).to(torch.int64)
        dist.all_reduce(last, op=dist.ReduceOp.MAX, group=norm.sync_group or dist.group.WORLD)
        g = int(last.item())
        return lane_bn_mask(lane_key_valid, rule, last=g).reshape(B * M), B * max(0, g - M)

    def forward(self, frame: dict, memory: dict | None = None, taps: bool = False,
                need_memory: bool = True):
        """-> (outputs, new memory). need_memory=False (the last frame of a clip): the new
        memory is None, and the frozen block's last layer computes only the N agent tokens the
        heads read (lane tokens are keys only). Training or eval is the module's mode (the
        caller's `train()` / `eval()`). With model.fast the encoders and the frozen block run
        their pmtorch.fast drop-ins (the same values)."""
        dev, dt = self.actor_type_embed.device, self.actor_type_embed.dtype
        f = {k: (v.to(dt) if v.is_floating_point() else v)
             for k, v in to_tensors(frame, dev).items()}
        missing = [k for k in INPUT_FIELDS if k not in f]
        if missing:
            raise KeyError(f"frame is missing fields {missing}")
        t: dict[str, torch.Tensor] = {}
        tap = (lambda k, v: t.__setitem__(k, v)) if taps else (lambda k, v: None)
        cfg = self.cfg
        B, N, T = f["x_valid"].shape
        M, P = f["lane_valid"].shape[1:]
        packed = cfg.model.fast and cfg.model.pack_encoders
        bucketed = fast.bucketed(cfg.model.pack_buckets, dev)

        # Agent history (B, N, T, 4) -> (B*N, 4, T) -> (B, N, D), zero for padded agents.
        x_valid = f["x_valid"].to(dt)
        hist = torch.cat([f["x_positions_diff"], f["x_velocity_diff"][..., None],
                          x_valid[..., None]], dim=-1)
        hist = hist.reshape(B * N, T, -1).transpose(1, 2)
        a_valid = f["x_key_valid"]
        if packed:   # only the valid agents are encoded (UPSTREAM_SPEC B.2)
            actor = fast.encode_agents(self.hist_embed, hist, a_valid, bucketed)
        else:
            actor = self.hist_embed(hist).view(B, N, -1) * a_valid[..., None].to(dt)
        tap("hist_embed", actor)

        # Lanes (B, M, P, 3) -> (B*M, P, 3) -> (B, M, D); the padded lanes upstream's collate
        # makes count toward the BatchNorm statistics (UPSTREAM_SPEC B.3, model.lane_bn_rows).
        l_valid = f["lane_valid"].to(dt)[..., None]
        lane_in = torch.cat([f["lane_positions"] * l_valid - f["lane_centers"][:, :, None],
                             l_valid], dim=-1).reshape(B * M, P, -1)
        counted, extra = self._lane_bn_rows(f["lane_key_valid"])                   # (B*M,), int
        weight = counted.to(dt)
        if extra:   # zero lanes other processes' batches pad to: one row of that weight
            lane_in = torch.cat([lane_in, lane_in.new_zeros(1, P, lane_in.shape[-1])])
            weight = torch.cat([weight, weight.new_full((1,), extra)])
        if packed:   # the non-zero lanes and one all-zero lane standing for the others
            lane = fast.encode_lanes(self.lane_embed, lane_in, weight, bucketed)
        else:
            lane = self.lane_embed(lane_in, weight=weight)
        lane = lane[:B * M].view(B, M, -1)
        tap("lane_embed", lane)

        actor = actor + self.actor_type_embed[f["x_type"].long()]
        lane = lane + self.lane_type_embed
        ang = torch.cat([f["x_angles"][..., -1], f["lane_angles"]], dim=1)       # (B, S)
        ctr = torch.cat([f["x_centers"], f["lane_centers"]], dim=1)              # (B, S, 2)
        pos = self.pos_embed(torch.cat([ctr, torch.cos(ang)[..., None],
                                        torch.sin(ang)[..., None]], dim=-1))     # (B, S, D)
        tap("pos_embed", pos)
        x = torch.cat([actor, lane], dim=1) + pos                                # (B, S, D)
        tap("tokens", x)
        key_valid = torch.cat([a_valid, f["lane_key_valid"]], dim=1)             # (B, S)
        type_mask = torch.cat([torch.ones_like(a_valid), torch.zeros_like(f["lane_key_valid"])],
                              dim=1)                                             # (B, S)
        zero_pose = x.new_zeros(B, cfg.model.pose_dim)
        mem_pose = zero_pose if memory is None else torch.stack([
            f["timestamp"] - memory["timestamp"], _wrap(f["theta"] - memory["theta"]),
            f["origin"][:, 0] - memory["origin"][:, 0],
            f["origin"][:, 1] - memory["origin"][:, 1]], dim=-1)                 # (B, 4)

        if cfg.model.scene_stream:
            if memory is None:
                mem_x, mem_valid, mem_type = x, key_valid, type_mask
            else:
                mem_x, mem_valid = memory["x_encoder"], memory["x_valid"]
                mem_type = memory["x_type_mask"]
            # actors see every valid memory token, lanes only the memory lanes: (B, S, S')
            mask = mem_valid[:, None, :] & (type_mask[:, :, None] | ~mem_type[:, None, :])
            new = self.scene_interact(x, mem_x, zero_pose, mem_pose, mask=mask)
            x = torch.where(key_valid[..., None], new, x)
            tap("scene_interact", x)

        for i, blk in enumerate(self.blocks):
            x = blk(x, kv_valid=key_valid)
            tap(f"blocks.{i}", x)
        x = self.norm(x)
        tap("norm", x)
        if cfg.llm.enabled:
            h = self.llm_in(x)
            tap("llm_in", h)
            n_query = None if need_memory else N                # last frame: agents only
            with llm_autocast(dev, cfg.llm.compute_dtype):
                if cfg.model.fast and cfg.llm.pack_tokens:       # the real tokens only
                    h = fast.fast_llm(self.llm, h, key_valid, t if taps else None, n_query,
                                      bucketed)
                else:
                    h = self.llm(h, kv_valid=key_valid, taps=t if taps else None,
                                 n_query=n_query)
            h = h.to(dt)
            tap("llm", h)
            h = self.llm_out(h)
            tap("llm_out", h)
            x = self.post_norm(h)
            tap("post_norm", x)

        x_mode, y_hat, pi = self.decoder(x[:, 0])
        y_hat_others = self.dense_predictor(x[:, 1:N])
        tap("x_mode", x_mode)
        tap("y_hat", y_hat)
        tap("pi", pi)
        tap("y_hat_others", y_hat_others)
        rot = rotation(f["theta"])                                               # (B, 2, 2)

        if cfg.model.trajectory_stream and memory is not None:
            step = cfg.data.step_seconds
            idx = ((f["timestamp"] - memory["timestamp"]) / step).long() - 1    # (B,), = 9
            idx = idx.clamp(0, y_hat.shape[2] - 1)
            glo = memory["glo_y_hat"]                                            # (B, K, F, 2)
            now = torch.gather(glo, 2, idx[:, None, None, None].expand(-1, glo.shape[1], 1, 2))
            mem_traj = torch.einsum("bkfi,bij->bkfj", glo - now, rot)            # (B, K, F, 2)
            K = y_hat.shape[1]
            cur_add = self.traj_embed(y_hat.detach().reshape(B, K, -1))         # (B, K, D)
            mem_add = self.traj_embed(mem_traj.reshape(B, K, -1))
            x_mode = self.traj_interact(x_mode, memory["x_mode"], zero_pose, mem_pose,
                                        x_add=cur_add, mem_add=mem_add)
            tap("traj_interact", x_mode)
            y_hat = y_hat + self.stream_loc(x_mode).view_as(y_hat)
            tap("y_hat_refined", y_hat)

        outputs = {"y_hat": y_hat, "pi": pi, "y_hat_others": y_hat_others}
        if taps:
            outputs["taps"] = t
        if not need_memory:
            return outputs, None
        new_memory = {
            "x_encoder": x, "x_valid": key_valid, "x_type_mask": type_mask,
            "origin": f["origin"], "theta": f["theta"], "timestamp": f["timestamp"],
            "x_mode": x_mode,
            "glo_y_hat": torch.einsum("bkfi,bji->bkfj", y_hat.detach(), rot),
        }
        return outputs, new_memory


def build_model(cfg: Config, llm_tensors: dict | None = None, seed: int = 0,
                device=None) -> PanguMotion:
    """A PanguMotion with the upstream initialisation (seeded, global RNG untouched) and the
    frozen block's weights (`llm_tensors` in the pmcore.llm_weights layout, by default
    `resolve_llm_weights(cfg.llm, seed)`). `model.llm_sha256` records their identity."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = PanguMotion(cfg)
        init_weights(model)
    if cfg.llm.enabled:
        sha = "given"
        if llm_tensors is None:
            llm_tensors, sha = resolve_llm_weights(cfg.llm, seed)
        model.llm.load_tensors(llm_tensors)
        model.llm_sha256 = sha
    if device is not None:
        model.to(device)
    return model


class Forecaster(StreamForecaster):
    """Online use (pmcore.online.StreamForecaster: `step(frame) -> outputs`, `forecast(
    online_frame) -> Prediction`, `reset()`, `memory`, `frames_seen`, `last_timing`).

    frame: one sub-scene's arrays (pmcore.contract.frame of a batch, B may be 1, or an
    `OnlineFrame.arrays` of pmcore.online), numpy or torch; outputs are tensors. The first call
    (and the first after `reset()`) runs without memory. Eval mode, no autograd, on the model's
    device. The twin of pmjax.model.Forecaster.
    """

    def __init__(self, model: PanguMotion):
        self.model = model.eval()
        self.reset()

    def _run(self, frame: dict, memory):
        self.model.eval()
        with torch.inference_mode():
            return self.model(frame, memory)

    def _host(self, outputs: dict) -> dict:
        return {k: v.cpu().numpy() for k, v in outputs.items()}
