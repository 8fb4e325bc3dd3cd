"""parity: converters between checkpoints and twins, and the twin parity check.

Modules: sources (lazy tensor readers), hf (HF / Meta LLM checkpoints -> LLM weights file),
naming (pmtorch key <-> pmjax path table, strict converters), twins (whole-model conversion),
ckpt (trained checkpoints torch <-> jax), upstream (upstream Lightning checkpoints),
check + train_parts + sweep (`parity check`, one preset or all), bench (`parity bench`: both
twins' benches side by side), cli (`parity` command). The only package importing both
torch and jax.
"""
