"""pmcore.trainspec in both twins: the frames a model trains on, the schedule, the log row, and
the same clip loss (total and per frame) in pmjax and pmtorch for every stream switch, the
twins holding the same weights (parity.twins converts pmtorch's into pmjax)."""

import math
import warnings

import numpy as np
import pytest

from pmcore.config import load_config
from pmcore.trainspec import (FRAME_KEYS, LOSS_PARTS, TRAIN_ROW, JsonlLog, ResumePoint,
                              frames_trained, lr_at_epoch, next_position, run_epochs, train_row)
from torch_fakes import fake_batch

NO_DROPOUT = ["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
              "model.agent_drop_path=0.0"]


def test_frames_rule_is_upstreams():
    """UPSTREAM_SPEC D.2: a stream model sums every frame; BaseLightningModule (no streams)
    trains data[-1] only."""
    assert frames_trained(3, True) == [0, 1, 2]
    assert frames_trained(3, False) == [2]
    assert frames_trained(1, False) == [0]


def test_one_schedule_for_floats_and_arrays():
    """The float path (pmtorch) and the array path (pmjax's optax schedule, traced on the
    step count) of lr_at_epoch, against the formula of UPSTREAM_SPEC D.3 written out."""
    import jax.numpy as jnp

    tc = load_config("pangumotion").train   # 80 epochs, warmup round(80 * 0.167) = 13
    assert math.isclose(lr_at_epoch(tc, 0), 1e-3 / 13)
    assert math.isclose(lr_at_epoch(tc, 12), 1e-3)
    for e in (0, 5, 12, 13, 40, 79):
        want = (1e-3 * (e + 1) / 13 if e < 13
                else 1e-5 + 0.5 * (1e-3 - 1e-5) * (1 + math.cos(math.pi * (e - 13) / 67)))
        assert math.isclose(lr_at_epoch(tc, e), want, rel_tol=1e-12)
        assert math.isclose(float(lr_at_epoch(tc, jnp.int32(e), xp=jnp)), want, rel_tol=1e-6)


def test_train_row_schema_and_positions():
    m = {"loss": 1.0, "grad_norm": 2.0, "reg_loss": 0.5, "cls_loss": 0.3,
         "others_reg_loss": 0.2, "minADE6": 3.0, "minFDE6": 4.0}
    row = train_row(7, 1, 1e-3, m, 0.5)
    assert tuple(row) == TRAIN_ROW and row["split"] == "train"
    with pytest.raises(KeyError, match="reg"):   # pmtorch's former part names are refused
        train_row(7, 1, 1e-3, {**{k: v for k, v in m.items() if k != "reg_loss"}, "reg": 0.5},
                  0.5)
    assert next_position(2, 4, 4) == (3, 0) and next_position(2, 3, 4) == (2, 3)
    p = ResumePoint(9, 2, 3)
    assert ResumePoint.from_meta(p.meta(data_seed=1, world=2)) == p


class _Batches:
    """3 batches per epoch, batch k of epoch e named "e{e}b{k}" (pmcore.loader's interface)."""

    def __len__(self):
        return 3

    def epoch(self, e, start=0):
        return ({"scenario_id": [f"e{e}b{k}"]} for k in range(start, 3))


def _drive(tmp_path, point, loss=lambda name: 1.0):
    """run_epochs over _Batches with recording callables: (result, events, log rows)."""
    import json

    cfg = load_config("tiny", ["train.epochs=3", "train.log_every=2",
                               "train.ckpt_every_steps=4", "train.eval_every_epochs=2"])
    events, log = [], JsonlLog(tmp_path / "log.jsonl")
    metrics = {"grad_norm": 1.0, **{k: 0.1 for k in LOSS_PARTS}, "minADE6": 2.0, "minFDE6": 3.0}

    def step(batch):
        events.append(("step", batch["scenario_id"][0]))
        return {"loss": loss(batch["scenario_id"][0]), **metrics}

    res = run_epochs("t", cfg, _Batches(), _Batches(), point, log,
                     step=step, evaluate=lambda: {"minADE6": 1.5, "val_loss": 0.5},
                     save=lambda p, m=None: events.append(("save", p, m is not None)),
                     set_lr=lambda lr: events.append(("lr", lr)), first_step_note="note",
                     progress=False, echo=lambda line: events.append(("echo", line)))
    rows = [json.loads(x) for x in log.path.read_text().splitlines()] if log.path.exists() else []
    return cfg, res, events, rows


def test_one_epoch_loop_steps_logs_checkpoints_and_resumes(tmp_path):
    """pmcore.trainspec.run_epochs, the loop of both twins' fit: every batch once in order,
    the epoch's learning rate, train rows at step 1 / every log_every / an epoch's last batch,
    step checkpoints with the next batch's position, validation at eval_every_epochs and the
    end (a best-k offer, then the epoch-end checkpoint), and a resumed loop that continues the
    straight one."""
    import json

    from pmcore.errors import NonFiniteError

    cfg, res, ev, rows = _drive(tmp_path / "a", ResumePoint())
    steps = [e[1] for e in ev if e[0] == "step"]
    assert steps == [f"e{e}b{k}" for e in range(3) for k in range(3)]
    assert ev[1] == ("echo", "note") and [e for e in ev if e == ("echo", "note")] == [ev[1]]
    assert [e[1] for e in ev if e[0] == "lr"] == [lr_at_epoch(cfg.train, e) for e in range(3)]
    saves = [(e[1].step, e[1].epoch, e[1].batch_in_epoch, e[2]) for e in ev if e[0] == "save"]
    assert saves == [(3, 1, 0, False), (4, 1, 1, False), (6, 2, 0, True), (6, 2, 0, False),
                     (8, 2, 2, False), (9, 3, 0, True), (9, 3, 0, False)]
    assert [r["step"] for r in rows if r["split"] == "train"] == [1, 2, 3, 4, 6, 8, 9]
    assert [(r["step"], r["epoch"]) for r in rows if r["split"] == "val"] == [(6, 1), (9, 2)]
    assert res == {"step": 9, "epoch": 2, "history": [r for r in rows if r["split"] == "val"],
                   "complete": False}

    _, res2, ev2, rows2 = _drive(tmp_path / "b", ResumePoint(4, 1, 1))
    assert [e[1] for e in ev2 if e[0] == "step"] == steps[4:]
    assert [r["step"] for r in rows2] == [r["step"] for r in rows if r["step"] > 4]
    assert res2["step"] == 9 and res2["history"] == res["history"]

    with pytest.raises(NonFiniteError, match=r"train step 5.*e1b1"):
        _drive(tmp_path / "c", ResumePoint(),
               loss=lambda name: float("nan") if name == "e1b1" else 1.0)
    logged = (tmp_path / "c" / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in logged] == [1, 2, 3, 4]   # nothing of step 5


def _smooth_l1(d):
    d = np.abs(d)
    return np.where(d < 1, 0.5 * d * d, d - 0.5)


def test_frame_loss_by_hand_in_both_twins():
    """reg / cls / others of one frame against a float64 NumPy computation of D.1, in both
    twins, under the one set of part names."""
    import jax.numpy as jnp
    import torch

    from pmjax.loss import frame_loss as jax_frame_loss
    from pmtorch.loss import frame_loss as torch_frame_loss

    rng = np.random.default_rng(0)
    B, N, K, F = 3, 4, 6, 60
    y_hat = rng.normal(size=(B, K, F, 2)) * 3
    pi = rng.normal(size=(B, K))
    others = rng.normal(size=(B, N - 1, F, 2)) * 2
    target = rng.normal(size=(B, N, F, 2)) * 3
    valid = rng.random((B, N, F)) < 0.6
    y = target[:, 0]
    best = np.linalg.norm(y_hat - y[:, None], axis=-1).sum(-1).argmin(-1)
    reg = _smooth_l1(y_hat[np.arange(B), best] - y).mean()
    logp = pi - np.log(np.exp(pi).sum(-1, keepdims=True))
    cls = -logp[np.arange(B), best].mean()
    mask = valid[:, 1:]
    oth = (_smooth_l1(others - target[:, 1:]) * mask[..., None]).sum() / (2 * mask.sum())
    want = dict(zip(LOSS_PARTS, (reg, cls, oth)))

    out = {"y_hat": y_hat, "pi": pi, "y_hat_others": others}
    frame = {"target": target, "target_valid": valid}
    t_loss, t_parts = torch_frame_loss({k: torch.from_numpy(v) for k, v in out.items()}, frame)
    j_loss, j_parts = jax_frame_loss({k: jnp.asarray(v, jnp.float32) for k, v in out.items()},
                                     {"target": jnp.asarray(target, jnp.float32),
                                      "target_valid": jnp.asarray(valid)})
    for parts, loss, rtol in ((t_parts, t_loss, 1e-12), (j_parts, j_loss, 2e-6)):
        assert set(parts) == set(LOSS_PARTS)
        for k in LOSS_PARTS:
            assert math.isclose(float(parts[k]), want[k], rel_tol=rtol), k
        assert math.isclose(float(loss), reg + cls + oth, rel_tol=rtol)


# (scene_stream, trajectory_stream, llm.kind): every stream switch with tiny's LLM block, and
# the two extremes without it. The suite runs the two that decide the frames rule (no stream,
# both streams: ~30 s of eager JAX on 2 shared cores); the rest are re-proofs behind `heavy`.
_heavy = pytest.mark.heavy
SWEEP = [(False, False, "pangu"), (True, True, "pangu"),
         pytest.param(True, False, "pangu", marks=_heavy),
         pytest.param(False, True, "pangu", marks=_heavy),
         pytest.param(False, False, "none", marks=_heavy),
         pytest.param(True, True, "none", marks=_heavy)]


@pytest.mark.parametrize("sc,at,llm", SWEEP)
def test_the_same_clip_loss_in_both_twins(sc, at, llm):
    """The train-mode clip loss of one three-frame batch, pmtorch against pmjax with the same
    weights: the total, the number of trained frames and each frame's loss and parts (within
    float32 rounding). A twin that trained other frames than pmcore.trainspec says (e.g. every
    frame of a model without streams) differs in the frame count and the total."""
    import jax.numpy as jnp
    import torch

    from parity import twins
    from pmcore.contract import model_arrays
    from pmjax.loss import clip_loss as jax_clip_loss
    from pmtorch.loss import clip_loss as torch_clip_loss
    from pmtorch.model import build_model

    cfg = load_config("tiny", NO_DROPOUT + [f"model.scene_stream={str(sc).lower()}",
                                            f"model.trajectory_stream={str(at).lower()}",
                                            f"llm.kind={llm}"])
    G = cfg.data.num_frames
    assert G == 3
    batch = fake_batch(cfg, B=3, N=5, M=7, n_valid=[5, 2, 4], m_valid=[7, 3, 5], seed=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = build_model(cfg, seed=1)
    j, _ = twins.torch_to_jax_model(t)
    t.train()
    with torch.no_grad():
        t_loss, t_aux = torch_clip_loss(t, {k: torch.from_numpy(np.ascontiguousarray(v))
                                            for k, v in model_arrays(batch).items()}, cfg)
    j_loss, j_aux = jax_clip_loss(j, {k: jnp.asarray(v) for k, v in model_arrays(batch).items()},
                                  None, train=True)
    want = frames_trained(G, sc or at)
    assert len(t_aux["frames"]) == len(j_aux["frames"]) == len(want)
    for ft, fj in zip(t_aux["frames"], j_aux["frames"]):
        for k in FRAME_KEYS:
            np.testing.assert_allclose(float(fj[k]), float(ft[k]), rtol=2e-5, atol=1e-6,
                                       err_msg=k)
    np.testing.assert_allclose(float(j_loss), float(t_loss), rtol=2e-5)
    for k in LOSS_PARTS:
        np.testing.assert_allclose(float(j_aux["parts"][k]), float(t_aux["parts"][k]),
                                   rtol=2e-5, atol=1e-6, err_msg=k)
    # the trained frames are the ones named: the last frame's loss alone, without streams
    if not (sc or at):
        fr = {k: torch.from_numpy(np.ascontiguousarray(v[G - 1]))
              for k, v in model_arrays(batch).items()}
        from pmtorch.loss import frame_loss
        with torch.no_grad():
            out, _ = t(fr, None, need_memory=False)
            alone, _ = frame_loss(out, fr, cfg)
        np.testing.assert_allclose(float(t_loss), float(alone), rtol=1e-6)
