"""The upstream anchors (../shared/data/upstream/ANCHORS.md) and the project's speed goals, and the
analytic FLOPs of the LLM block that the achieved rates divide by.

The anchors were measured on a Sapphire-Rapids class CPU (AVX-512 with bf16, AMX); a ratio
against them compares like with like only on that CPU kind (pmbench.cpu.anchor_class).
Shape letters: H LLM hidden, I LLM intermediate, Dh head dim.
"""

from __future__ import annotations

from pmcore.config import LLMConfig

__all__ = ["UPSTREAM_TRAIN_SAMPLES_PER_S", "UPSTREAM_MATMUL_GFLOPS_PER_S",
           "UPSTREAM_TRAIN_PER_MATMUL", "UPSTREAM_INFER_MS", "GOAL_TRAIN_OVER_UPSTREAM",
           "GOAL_LLM_OVER_MATMUL", "GOAL_LATENCY_RATIO", "GOAL_LOADER_OVER_TRAIN",
           "GOAL_ORT_OVER_EAGER", "GOAL_ONLINE_OVERHEAD", "llm_flops"]

# Upstream anchors (ANCHORS.md, Sapphire Rapids): RealMotion_pangu trains at 2.29 samples/s
# on the anchor batch B = 8 while torch's fp32 2048^3 matmul runs at 201 GFLOP/s; inference at
# B = 1 (00a0ec58, three frames) takes 219 ms for RealMotion_pangu and 114 ms for RealMotion.
UPSTREAM_TRAIN_SAMPLES_PER_S = 2.29
UPSTREAM_MATMUL_GFLOPS_PER_S = 201.0
UPSTREAM_TRAIN_PER_MATMUL = UPSTREAM_TRAIN_SAMPLES_PER_S / UPSTREAM_MATMUL_GFLOPS_PER_S  # U
UPSTREAM_INFER_MS = {"pangumotion": 219.0, "realmotion": 114.0}

# Goals: train_samples_per_s / torch fp32 matmul GFLOP/s, as a multiple of U, per twin
# and LLM compute dtype; the LLM block's share of its framework's matmul rate for its dtype;
# PanguMotion / RealMotion inference latency (same twin); loader / train step throughput.
GOAL_TRAIN_OVER_UPSTREAM = {("jax", "float32"): 1.3, ("torch", "float32"): 1.2,
                            ("torch", "bfloat16"): 3.0}
GOAL_LLM_OVER_MATMUL = 0.7
GOAL_LATENCY_RATIO = 1.25
GOAL_LOADER_OVER_TRAIN = 5.0
# Deployment: ONNX Runtime's batch-1 stream step at least 1.5x as fast as pmtorch eager
# (PanguMotion), and the online builder + Forecaster under 10 % of the model's stream step.
GOAL_ORT_OVER_EAGER = 1.5
GOAL_ONLINE_OVERHEAD = 0.10


def llm_flops(cfg: LLMConfig, tokens: int, attn_pairs: int) -> float:
    """Analytic FLOPs of one forward of the LLM block (all layers; 2 per multiply-add).

    tokens: token rows pushed through the projections and the MLP; attn_pairs: (query, key)
    pairs scored (B * S * S padded, sum of S_b^2 for per-scene attention, T * T packed).
    Norms, softmax and bias adds are not counted (under 0.1 %).
    """
    H, I, Dh = cfg.hidden_size, cfg.intermediate_size, cfg.head_dim
    q, kv = cfg.num_heads * Dh, cfg.num_kv_heads * Dh
    per_token = 2 * H * (q + 2 * kv) + 2 * q * H + 3 * 2 * H * I
    per_pair = 2 * 2 * q                                     # q k^T and p v, every head
    return float(len(cfg.layers) * (per_token * tokens + per_pair * attn_pairs))
