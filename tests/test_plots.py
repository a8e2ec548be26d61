"""pipeline.viz.plots: figures written as palette PNGs that look like matplotlib's own."""

from __future__ import annotations

import io

import numpy as np


def test_palette_png_is_the_drawing_within_a_few_levels(tmp_path):
    """A figure like the per-capture ones (lines of several colours, dots, text, a 3-D axes' panes): the
    palette PNG holds every pixel within 20 levels of matplotlib's RGBA PNG, 3 on average, keeps white
    white, and is under half its size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from pipeline.viz.plots import save_png

    rng = np.random.default_rng(2)
    fig = plt.figure(figsize=(8, 4), dpi=110)
    ax = fig.add_subplot(1, 2, 1)
    t = np.linspace(0, 10, 2000)
    for k, col in enumerate(("k", "tab:blue", "tab:green", "tab:orange")):
        ax.plot(t, np.sin(t * (1 + k / 3)) + 0.05 * rng.normal(size=t.size), color=col, lw=0.8, label=col)
    ax.plot(t[::50], np.cos(t[::50]), ".", color="tab:red", ms=3, label="targets")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.plot(np.sin(t), np.cos(t), t / 10, color="tab:blue", lw=0.8)
    ax3.set_title("end-point paths")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    path = save_png(fig, tmp_path / "f.png")
    plt.close(fig)
    buf.seek(0)
    with Image.open(buf) as im:
        rgba = np.asarray(im.convert("RGBA"), dtype=int)
    with Image.open(path) as im:
        assert im.mode == "P" and im.size == (880, 440)
        back = np.asarray(im.convert("RGBA"), dtype=int)
    assert (rgba[..., 3] == 255).all() and (back[..., 3] == 255).all()
    err = np.abs(back - rgba)[..., :3].max(axis=-1)
    assert err.max() <= 20 and err.mean() < 3, (err.max(), err.mean())
    white = (rgba[..., :3] == 255).all(axis=-1)
    assert white.mean() > 0.5 and (back[white, :3] == 255).all()
    assert path.stat().st_size < 0.5 * len(buf.getvalue())
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]
