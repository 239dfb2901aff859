# `appliance show` and the render helpers: PNG size and aspect, missing pixels marked, overlays, refusals.
from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from appliance import cli  # noqa: E402
from appliance.errors import ImagingError  # noqa: E402
from appliance.imaging.render import (  # noqa: E402
    MISSING_BGR,
    draw_outline,
    draw_pose,
    height_image,
    save_png,
)
from appliance.scanfile import Scan, write_scan  # noqa: E402


def _scan(nr=100, nc=40, x_pitch=0.5, y_pitch=1.4):
    img = np.zeros((nr, nc), np.float32)
    img[30:70, 10:30] = 8.0
    img[80:90, 0:5] = np.nan
    return Scan(img, x_pitch, y_pitch, {"frame": "scanner", "repaired": False, "belt_x0_mm": 250.0})


def test_show_writes_a_png_of_the_right_size(tmp_path, capsys):
    scan = _scan()
    src = write_scan(tmp_path / "item.npz", scan)
    out = tmp_path / "item.png"
    assert cli.main(["show", str(src), "-o", str(out)]) == 0
    png = cv2.imread(str(out))
    want, tf = height_image(scan, title="item.npz")
    assert png.shape == want.shape
    # true aspect ratio: 100 rows x 0.5 mm = 50 mm tall, 40 cols x 1.4 mm = 56 mm wide
    cw, ch = tf.content_wh_px
    assert cw / ch == pytest.approx(56.0 / 50.0, rel=0.02)
    assert max(cw, ch) >= 600  # a small scan is upscaled to be visible
    # missing pixels are magenta where the transform says they are
    u, v = tf.point(85 * 0.5, 2 * 1.4)
    assert tuple(png[v, u]) == MISSING_BGR
    u, v = tf.point(50 * 0.5, 20 * 1.4)
    assert tuple(png[v, u]) != MISSING_BGR
    assert "wrote" in capsys.readouterr().out


def test_show_refuses_a_malformed_scan_clearly(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, range_mm=np.zeros((4, 4), np.int32), x_pitch_mm=0.5, y_pitch_mm=1.4)
    assert cli.main(["show", str(bad), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "bad.npz" in err and "float32" in err
    assert not (tmp_path / "x.png").exists()
    flat = tmp_path / "flat.npz"
    np.savez(flat, range_mm=np.zeros(4, np.float32), x_pitch_mm=0.5, y_pitch_mm=1.4)
    assert cli.main(["show", str(flat), "-o", str(tmp_path / "y.png")]) == 2
    assert "2-D" in capsys.readouterr().err


def test_show_refuses_a_non_png_output(tmp_path, capsys):
    src = write_scan(tmp_path / "s.npz", _scan())
    assert cli.main(["show", str(src), "-o", str(tmp_path / "s.jpg")]) == 2
    assert ".png" in capsys.readouterr().err


def test_show_repair_and_fixed_range(tmp_path):
    src = write_scan(tmp_path / "s.npz", _scan())
    out = tmp_path / "s.png"
    assert cli.main(["show", str(src), "-o", str(out), "--repair", "--z-range", "0", "20"]) == 0
    assert cv2.imread(str(out)) is not None


def test_overlays_land_where_the_mm_say(tmp_path):
    scan = _scan()
    img, tf = height_image(scan)
    mask = np.isfinite(scan.range_mm) & (scan.range_mm > 4)
    draw_outline(img, tf, mask, (255, 255, 255), "slab")
    # the slab's top-left corner (row 30, col 10): its pixel edge, in mm
    u, v = tf.point(30 * 0.5 - 0.25, 10 * 1.4 - 0.7)
    patch = img[v - 2:v + 3, u - 2:u + 3]
    assert (patch == 255).all(axis=2).any()
    before = img.copy()
    draw_pose(img, tf, 25.0, 28.0, 30.0, outline_xy_mm=np.array([[-5, -5], [5, -5], [5, 5], [-5, 5]]),
              label="pose", colour=(0, 255, 0))
    u, v = tf.point(25.0, 28.0)
    assert tuple(img[v, u]) == (0, 255, 0)
    assert (img != before).any(axis=2).sum() > 100
    with pytest.raises(ImagingError, match="mask shape"):
        draw_outline(img, tf, np.zeros((3, 3), bool), (0, 0, 255))
    p = save_png(tmp_path / "o.png", img)
    assert cv2.imread(str(p)).shape == img.shape


def test_all_missing_scan_still_renders_marked():
    scan = Scan(np.full((10, 10), np.nan, np.float32), 0.5, 0.5)
    img, tf = height_image(scan)
    u, v = tf.point(2.0, 2.0)
    assert tuple(img[v, u]) == MISSING_BGR
