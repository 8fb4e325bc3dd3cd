"""pmcore.viz: PNGs are written, of the right size, and actually draw something."""

import json

import matplotlib.image as mpimg
import numpy as np
import pytest

from pmcore.batching import collate
from pmcore.viz import DPI, FIGSIZE, batch_item, plot_learning_curve, plot_scene
from test_batching import CFG, fake_sample


def _drawn_fraction(png) -> float:
    img = mpimg.imread(png)[..., :3]
    return float((np.abs(img - 1.0).sum(-1) > 0.05).mean())  # non-white pixels


def _colour_pixels(png, rgb) -> int:
    img = mpimg.imread(png)[..., :3]
    return int((np.abs(img - np.array(rgb)).sum(-1) < 0.15).sum())


def _scene():
    s = fake_sample(4, 6, 0)
    # place things inside the plotted window
    s["x_positions"] = (s["x_positions"] - 1.0) * 20
    s["lane_positions"] = (s["lane_positions"] - 1.0) * 40
    s["x_centers"] = s["x_positions"][:, :, -1]
    return s


def test_plot_scene_writes_image_with_modes(tmp_path):
    s = _scene()
    pred = np.stack([np.linspace([0, 0], [30 * np.cos(a), 30 * np.sin(a)], CFG.future_steps)
                     for a in np.linspace(-1, 1, 6)])
    with_modes = plot_scene(s, pred=pred, probs=np.full(6, 1 / 6), path=tmp_path / "a" / "s.png")
    plain = plot_scene(s, path=tmp_path / "plain.png")
    img = mpimg.imread(with_modes)
    assert img.shape[:2] == (int(FIGSIZE[1] * DPI), int(FIGSIZE[0] * DPI))
    assert with_modes.stat().st_size > 1000
    assert _drawn_fraction(with_modes) > 0.02
    purple = (0x94 / 255, 0x67 / 255, 0xbd / 255)  # tab:purple, the predicted modes
    assert _colour_pixels(with_modes, purple) > 50 and _colour_pixels(plain, purple) == 0


def test_plot_scene_takes_a_batch_item_and_a_test_sample(tmp_path):
    batch = collate([fake_sample(2, 3, 1), _scene()], CFG)
    item = batch_item(batch, 1)
    assert item["x_positions"].shape[0] == CFG.num_frames and isinstance(item["scenario_id"],
                                                                        np.str_)
    out = plot_scene(item, path=tmp_path / "b.png", frame=0)
    assert _drawn_fraction(out) > 0.02
    test_sample = fake_sample(3, 4, 2, targets=False)
    assert _drawn_fraction(plot_scene(test_sample, path=tmp_path / "t.png", extent=5)) > 0.01


def _kept_figures(monkeypatch) -> list:
    """The figures pmcore.viz draws, kept open (plt.close is recorded instead of run)."""
    import pmcore.viz as viz

    figs = []
    monkeypatch.setattr(viz.plt, "close", figs.append)
    return figs


def test_plot_scene_legend_and_metre_axes(tmp_path, monkeypatch):
    figs = _kept_figures(monkeypatch)
    s = _scene()
    pred = np.zeros((3, CFG.future_steps, 2))
    pred[:, :, 0] = np.linspace(0, 10, CFG.future_steps)[None] * np.array([1, 2, 3])[:, None]
    plot_scene(s, pred=pred, probs=np.array([0.2, 0.5, 0.3]), path=tmp_path / "s.png")
    (ax,) = figs[0].axes
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    # the modes in the order of their probabilities, each once, after the scene's entries
    assert labels[-3:] == ["mode 2: p = 0.50", "mode 3: p = 0.30", "mode 1: p = 0.20"]
    assert "focal history" in labels and "focal ground truth" in labels
    assert "lane centrelines" in labels and len(labels) == len(set(labels))
    assert "(m" in ax.get_xlabel() and "(m)" in ax.get_ylabel()


def test_plot_learning_curve(tmp_path, monkeypatch):
    figs = _kept_figures(monkeypatch)
    run = tmp_path / "my_run"
    run.mkdir()
    log = run / "log.jsonl"
    lines = [{"step": i, "split": "train", "loss": 5.0 / (1 + i), "minADE6": 3.0 - 0.01 * i,
              "epoch": i // 10} for i in range(1, 50)]
    lines += [{"step": 10 * e, "epoch": e, "split": "val", "minADE6": 2.0 - 0.2 * e,
               "val_loss": 4.0 - 0.3 * e} for e in range(1, 5)]
    log.write_text("\n".join(json.dumps(r) for r in lines) + "\n")
    png = plot_learning_curve(log, tmp_path / "curve.png")
    img = mpimg.imread(png)
    assert img.shape[:2] == (400, 1000) and _drawn_fraction(png) > 0.02
    assert _colour_pixels(png, (0xd6 / 255, 0x27 / 255, 0x28 / 255)) > 20  # tab:red val minADE6
    fig = figs[0]
    assert fig._suptitle.get_text() == "my_run: learning curve"
    loss_ax, ade_ax = fig.axes
    series = {line.get_label(): line.get_xydata() for ax in fig.axes for line in ax.get_lines()}
    assert set(series) == {"train loss (batch)", "val loss", "train minADE6 (batch)",
                           "val minADE6"}
    # validation and training batches are separate series, each of its own rows only
    np.testing.assert_allclose(series["val minADE6"], [[10 * e, 2.0 - 0.2 * e]
                                                        for e in range(1, 5)])
    assert len(series["train minADE6 (batch)"]) == 49
    assert [t.get_text() for t in ade_ax.get_legend().get_texts()] == [
        "train minADE6 (batch)", "val minADE6"]
    assert loss_ax.get_legend() is not None and "(m)" in ade_ax.get_ylabel()
    # a log of train rows only draws no validation series (old logs: no "split" key)
    only_train = tmp_path / "train.jsonl"
    only_train.write_text("\n".join(json.dumps({"step": i, "loss": 1.0, "minADE6": 2.0})
                                     for i in range(1, 4)) + "\n")
    plot_learning_curve(only_train, tmp_path / "t.png", title="t")
    assert {line.get_label() for ax in figs[-1].axes for line in ax.get_lines()} == {
        "train loss (batch)", "train minADE6 (batch)"}
    assert _colour_pixels(tmp_path / "t.png", (0xd6 / 255, 0x27 / 255, 0x28 / 255)) == 0
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"step": 1, "loss": 2}\nnot json\n')
    with pytest.raises(ValueError, match="bad.jsonl:2"):
        plot_learning_curve(bad, tmp_path / "x.png")
