"""PanguMotion in Flax NNX (docs/ARCHITECTURE.md): one sub-scene per call, memory explicit.

Shape letters: B batch, N agents, M lanes, P lane points, T history, F future, K modes,
D = model.embed_dim, S = N + M tokens, H = llm.hidden_size.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pmcore.config import Config
from pmcore.llm_weights import resolve_llm_weights
from pmcore.masks import lane_bn_mask
from pmcore.online import StreamForecaster
from pmjax.agent_encoder import AgentEncoder
from pmjax.decoder import DensePredictor, MultimodalDecoder, PredictionHead
from pmjax.lane_encoder import LaneEncoder
from pmjax.layers import Block, LayerNorm, Mlp, linear
from pmjax.prng import normal_init, split_key
from pmjax.llm import LLMStack
from pmjax.stream import InteractionModule

__all__ = ["PanguMotion", "build_model", "rotation", "Forecaster", "MEMORY_KEYS"]

MEMORY_KEYS = ("x_encoder", "x_valid", "x_type_mask", "origin", "theta", "timestamp",
               "x_mode", "glo_y_hat")


def rotation(theta):
    """(B,) -> (B, 2, 2) R = [[cos, -sin], [sin, cos]]; local = (p - origin) @ R."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def _wrap(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


class PanguMotion(nnx.Module):
    """RealMotion / PanguMotion / LlamaMotion, chosen by the config switches."""

    def __init__(self, cfg: Config, *, rngs: nnx.Rngs):
        m, llm = cfg.model, cfg.llm
        D, F, K = m.embed_dim, cfg.data.future_steps, m.num_modes
        self.hist_embed = AgentEncoder(m, rngs=rngs)
        self.lane_embed = LaneEncoder(m, rngs=rngs)
        self.pos_embed = Mlp(4, D, D, rngs=rngs)
        normal = normal_init(0.02)
        self.actor_type_embed = nnx.Param(normal(rngs.params(), (m.num_actor_types, D)))
        self.lane_type_embed = nnx.Param(normal(rngs.params(), (1, 1, D)))
        self.scene_interact = InteractionModule(m, rngs=rngs) if m.scene_stream else None
        dpr = np.linspace(0.0, m.drop_path, m.encoder_depth)
        self.blocks = nnx.List([
            Block(D, m.num_heads, m.mlp_ratio, bias=m.attention_bias, drop=m.dropout,
                  attn_drop=m.attn_dropout, drop_path=float(dpr[i]), ln_eps=m.ln_eps, rngs=rngs)
            for i in range(m.encoder_depth)])
        self.norm = LayerNorm(D, m.ln_eps, rngs=rngs)
        if llm.enabled:
            self.llm_in = linear(D, llm.hidden_size, bias=False, init="torch", rngs=rngs)
            self.llm = LLMStack(llm, rngs=rngs)
            self.llm_out = linear(llm.hidden_size, D, bias=False, init="torch", rngs=rngs)
            self.post_norm = LayerNorm(D, m.ln_eps, rngs=rngs)
        else:
            self.llm_in = self.llm = self.llm_out = self.post_norm = None
        self.decoder = MultimodalDecoder(D, K, F, rngs=rngs)
        self.dense_predictor = DensePredictor(D, F, rngs=rngs)
        if m.trajectory_stream:
            self.traj_interact = InteractionModule(m, rngs=rngs)
            self.traj_embed = Mlp(F * 2, D, D, init="torch", rngs=rngs)
            self.stream_loc = PredictionHead(D, F * 2, init="torch", rngs=rngs)
        else:
            self.traj_interact = self.traj_embed = self.stream_loc = None
        self.future_steps, self.num_modes, self.embed_dim = F, K, D
        self.step_seconds = cfg.data.step_seconds
        self.lane_bn_rows = m.lane_bn_rows
        self.llm_identity = ""
        if m.fast:
            from pmjax import fast

            fast.install(self, cfg)

    # ------------------------------------------------------------------ tokens
    def _tokens(self, f, train, key, taps):
        B, N, T = f["x_valid"].shape
        M, P = f["lane_valid"].shape[1:]
        D = self.embed_dim
        agent_in = jnp.concatenate([f["x_positions_diff"], f["x_velocity_diff"][..., None],
                                    f["x_valid"][..., None].astype(jnp.float32)], -1)  # (B, N, T, 4)
        a = self.hist_embed(agent_in.reshape(B * N, T, -1), key=key).reshape(B, N, D)
        a = jnp.where(f["x_key_valid"][..., None], a, 0.0)                            # (B, N, D)
        pts = jnp.where(f["lane_valid"][..., None], f["lane_positions"], 0.0)
        pts = pts - f["lane_centers"][:, :, None]
        lane_in = jnp.concatenate([pts, f["lane_valid"][..., None].astype(jnp.float32)], -1)
        counted = lane_bn_mask(f["lane_key_valid"], self.lane_bn_rows).reshape(B * M)  # (B*M,)
        lanes = self.lane_embed(lane_in.reshape(B * M, P, -1), weight=counted,
                                train=train).reshape(B, M, D)
        if taps is not None:
            taps["hist_embed"], taps["lane_embed"] = a, lanes
        onehot = jax.nn.one_hot(f["x_type"], self.actor_type_embed.shape[0], dtype=a.dtype)
        a = a + onehot @ self.actor_type_embed[...]                                    # (B, N, D)
        lanes = lanes + self.lane_type_embed[...]
        ang_a, ang_l = f["x_angles"][..., -1], f["lane_angles"]
        pos = jnp.concatenate([
            jnp.concatenate([f["x_centers"], jnp.cos(ang_a)[..., None], jnp.sin(ang_a)[..., None]], -1),
            jnp.concatenate([f["lane_centers"], jnp.cos(ang_l)[..., None], jnp.sin(ang_l)[..., None]], -1),
        ], axis=1)                                                                      # (B, S, 4)
        pe = self.pos_embed(pos)
        x = jnp.concatenate([a, lanes], axis=1) + pe                                    # (B, S, D)
        if taps is not None:
            taps["pos_embed"], taps["tokens"] = pe, x
        return x

    @staticmethod
    def _memory_pose(f, memory):
        if memory is None:
            return jnp.zeros((f["theta"].shape[0], 4), f["theta"].dtype)
        return jnp.concatenate([
            (f["timestamp"] - memory["timestamp"])[:, None],
            _wrap(f["theta"] - memory["theta"])[:, None],
            f["origin"] - memory["origin"]], -1)                                        # (B, 4)

    # ----------------------------------------------------------------- forward
    def __call__(self, frame: dict, memory: dict | None = None, train: bool = False,
                 key=None, taps: bool = False, need_memory: bool = True):
        """frame: per-frame arrays (pmcore.contract.frame). Returns (outputs, new_memory).

        Dropout / drop-path run only with train=True and a PRNG key; BatchNorm uses batch
        statistics (and updates its running stats) when train=True. need_memory=False (the
        last frame of a clip): the new memory is None, and the frozen block's last layer
        computes only the N agent tokens the heads read (lane tokens are keys only).
        """
        f = {k: jnp.asarray(v) for k, v in frame.items()}
        t = {} if taps else None
        k_hist, k_scene, k_blocks, k_traj = split_key(key if train else None, 4)
        B, N = f["x_key_valid"].shape
        M = f["lane_key_valid"].shape[1]
        x = self._tokens(f, train, k_hist, t)
        key_valid = jnp.concatenate([f["x_key_valid"], f["lane_key_valid"]], 1)        # (B, S)
        type_mask = jnp.concatenate([jnp.ones((B, N), bool), jnp.zeros((B, M), bool)], 1)
        zero_pose = jnp.zeros((B, 4), f["theta"].dtype)
        mem_pose = self._memory_pose(f, memory)

        if self.scene_interact is not None:
            if memory is None:
                mem_x, mem_valid, mem_type = x, key_valid, type_mask
            else:
                mem_x, mem_valid, mem_type = (memory["x_encoder"], memory["x_valid"],
                                              memory["x_type_mask"])
            # actor queries see every memory token, lane queries only memory lanes (B.5)
            mask = type_mask[:, :, None] | ~mem_type[:, None, :]                       # (B, S, S')
            new = self.scene_interact(x, mem_x, zero_pose, mem_pose, kv_valid=mem_valid,
                                      mask=mask, key=k_scene)
            x = jnp.where(key_valid[..., None], new, x)
            if t is not None:
                t["scene_interact"] = x

        for i, (blk, k) in enumerate(zip(self.blocks, split_key(k_blocks, len(self.blocks)))):
            x = blk(x, kv_valid=key_valid, key=k)
            if t is not None:
                t[f"blocks.{i}"] = x
        x = self.norm(x)
        if t is not None:
            t["norm"] = x
        if self.llm is not None:
            h = self.llm_in(x)
            if t is not None:
                t["llm_in"] = h
            h = self.llm(h, kv_valid=key_valid, taps=t,
                         n_query=None if need_memory else N)  # last frame: agents only
            if t is not None:
                t["llm"] = h
            h = self.llm_out(h)
            x = self.post_norm(h)
            if t is not None:
                t["llm_out"], t["post_norm"] = h, x

        x_mode, y_hat, pi = self.decoder(x[:, 0])
        y_hat_others = self.dense_predictor(x[:, 1:N])
        if t is not None:
            t["x_mode"], t["y_hat"], t["pi"], t["y_hat_others"] = x_mode, y_hat, pi, y_hat_others

        rot = rotation(f["theta"])                                                     # (B, 2, 2)
        if self.traj_interact is not None and memory is not None:
            x_mode, y_hat = self._trajectory_stream(f, memory, x_mode, y_hat, rot, mem_pose,
                                                    zero_pose, k_traj)
            if t is not None:
                t["traj_interact"], t["y_hat_refined"] = x_mode, y_hat

        out = {"y_hat": y_hat, "pi": pi, "y_hat_others": y_hat_others}
        if t is not None:
            out["taps"] = t
        if not need_memory:
            return out, None
        new_memory = {
            "x_encoder": x, "x_valid": key_valid, "x_type_mask": type_mask,
            "origin": f["origin"], "theta": f["theta"], "timestamp": f["timestamp"],
            "x_mode": x_mode,
            "glo_y_hat": jnp.einsum("bkfi,bji->bkfj", jax.lax.stop_gradient(y_hat), rot),
        }
        return out, new_memory

    def _trajectory_stream(self, f, memory, x_mode, y_hat, rot, mem_pose, zero_pose, key):
        """B.8: refine x_mode against the previous frame's modes, add a y_hat correction."""
        B, K, F, _ = y_hat.shape
        step = jnp.asarray(self.step_seconds, f["timestamp"].dtype)   # as pmtorch: the input's dtype
        idx = ((f["timestamp"] - memory["timestamp"]) / step)
        idx = jnp.clip(idx.astype(jnp.int32) - 1, 0, F - 1)                            # (B,)
        glo = memory["glo_y_hat"]                                                        # (B, K, F, 2)
        pick = jax.nn.one_hot(idx, F, dtype=glo.dtype)                                # (B, F)
        now = jnp.einsum("bkfc,bf->bkc", glo, pick)[:, :, None]                         # (B, K, 1, 2)
        mem_traj = jnp.einsum("bkfi,bij->bkfj", glo - now, rot)                        # (B, K, F, 2)
        cur_add = self.traj_embed(jax.lax.stop_gradient(y_hat).reshape(B, K, F * 2))
        mem_add = self.traj_embed(mem_traj.reshape(B, K, F * 2))
        x_mode = self.traj_interact(x_mode, memory["x_mode"], zero_pose, mem_pose,
                                    x_add=cur_add, mem_add=mem_add, key=key)
        y_hat = y_hat + self.stream_loc(x_mode).reshape(B, K, F, 2)
        return x_mode, y_hat


def build_model(cfg: Config, llm_tensors: dict | None = None, seed: int = 0) -> PanguMotion:
    """A PanguMotion with upstream initialisation and the frozen LLM block loaded.

    llm_tensors: the pmcore.llm_weights file layout (PyTorch (out, in) weights); default
    `resolve_llm_weights(cfg.llm, seed)`. `model.llm_identity` records the block's identity
    (sha256 of the weights file, "random:<seed>", or "tensors" for explicit tensors).
    """
    model = PanguMotion(cfg, rngs=nnx.Rngs(seed))
    if cfg.llm.enabled:
        if llm_tensors is None:
            llm_tensors, ident = resolve_llm_weights(cfg.llm, seed)
        else:
            ident = "tensors"
        model.llm.load_tensors(llm_tensors)
        model.llm_identity = ident
    return model


def _forecast_steps(graphdef):
    """(first, next) jitted for a model graph, shared through pmjax.programs (key "forecast"):
    every Forecaster of the same graph (one per stream, or one per checkpoint of a run) reuses
    one compilation per frame shape."""
    from pmjax.programs import PROGRAMS

    def build():
        first = jax.jit(lambda s, f: nnx.merge(graphdef, s)(f, None))
        nxt = jax.jit(lambda s, f, m: nnx.merge(graphdef, s)(f, m))
        return first, nxt
    return PROGRAMS.get(("forecast", graphdef), build)


class Forecaster(StreamForecaster):
    """Online use (pmcore.online.StreamForecaster: `step(frame) -> outputs`, `forecast(
    online_frame) -> Prediction`, `reset()`, `memory`, `frames_seen`, `last_timing`).

    frame: one sub-scene's arrays (pmcore.contract.frame of a batch, B may be 1, or an
    `OnlineFrame.arrays` of pmcore.online); outputs are jax arrays. The first call (and the
    first after `reset()`) runs without memory. Eval mode, jitted (one compile per frame shape,
    plus one for the memory-less first frame), shared by every Forecaster of the same model
    graph (the weights are an argument). The twin of pmtorch.model.Forecaster.
    """

    def __init__(self, model: PanguMotion):
        self.graphdef, self.state = nnx.split(model)
        self._first, self._next = _forecast_steps(self.graphdef)
        self.reset()

    def _run(self, frame: dict, memory):
        f = {k: jnp.asarray(v) for k, v in frame.items()
             if not isinstance(v, np.ndarray) or v.dtype.kind != "U"}
        if memory is None:
            return self._first(self.state, f)
        return self._next(self.state, f, memory)

    def _host(self, outputs: dict) -> dict:
        return jax.device_get(outputs)
