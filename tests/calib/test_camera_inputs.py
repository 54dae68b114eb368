"""Board detection on generated images, and every bad input a user can give `calibrate camera`."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib.boards import parse_board
from calib.cli import main as calibrate_main
from calib.detect import charuco_board, detect_board, DetectorOptions
from calib.errors import FabScanError


def chessboard_image(cols=9, rows=6, square=40, tilt=0.0, size=(640, 480)) -> np.ndarray:
    """A grey image of a chessboard with ``cols`` x ``rows`` inner corners, slightly tilted."""
    sq_c, sq_r = cols + 1, rows + 1
    board = np.full(((sq_r + 2) * square, (sq_c + 2) * square), 255, np.uint8)
    for r in range(sq_r):
        for c in range(sq_c):
            if (r + c) % 2 == 0:
                board[(r + 1) * square:(r + 2) * square, (c + 1) * square:(c + 2) * square] = 0
    h, w = board.shape
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    W, H = size
    s = 0.8 * min(W / w, H / h)
    cx, cy = W / 2, H / 2
    dx, dy = w * s / 2, h * s / 2
    dst = np.float32([[cx - dx, cy - dy * (1 - tilt)], [cx + dx, cy - dy * (1 + tilt)],
                      [cx + dx, cy + dy * (1 + tilt)], [cx - dx, cy + dy * (1 - tilt)]])
    Hm = cv2.getPerspectiveTransform(src, dst)
    img = cv2.warpPerspective(board, Hm, size, flags=cv2.INTER_AREA, borderValue=200)
    return cv2.GaussianBlur(img, (3, 3), 0.7)


def write_images(folder, images):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, img in enumerate(images):
        p = folder / f"img{i:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    return paths


def run(args, capsys):
    rc = calibrate_main(["camera", *args, "--quiet", "--no-plots"])
    out = capsys.readouterr()
    return rc, out.out, out.err


def one_line_error(rc, err):
    assert rc != 0
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_detects_chessboard_sb_and_classic():
    img = chessboard_image(tilt=0.1)
    board = parse_board("chessboard:9x6:20mm")
    for det in ("sb", "classic"):
        d = detect_board(img, board, DetectorOptions(detector=det))
        assert d.found and len(d.ids) == 54 and d.method.startswith(det)


def test_detects_circle_grids_and_partial_charuco():
    # symmetric circle grid, dark circles on white
    img = np.full((480, 640), 255, np.uint8)
    for r in range(4):
        for c in range(5):
            cv2.circle(img, (150 + 80 * c, 100 + 80 * r), 18, 0, -1, cv2.LINE_AA)
    d = detect_board(img, parse_board("circles:5x4:20mm"))
    assert d.found and len(d.ids) == 20
    # asymmetric grid: OpenCV's layout, x = (2c + r%2) * s, y = r * s
    img = np.full((480, 640), 255, np.uint8)
    for r in range(7):
        for c in range(4):
            cv2.circle(img, (140 + 50 * (2 * c + r % 2), 60 + 50 * r), 15, 0, -1, cv2.LINE_AA)
    d = detect_board(img, parse_board("acircles:4x7:25mm"))
    assert d.found and len(d.ids) == 28
    # ChArUco, with a part of the board covered: a partial detection is kept with its ids
    board = parse_board("charuco:7x5:30mm:22mm:DICT_4X4_50")
    img = charuco_board(board).generateImage((700, 500), marginSize=40)
    full = detect_board(img, board)
    assert full.found and len(full.ids) == 24
    img[:, :260] = 255
    part = detect_board(img, board)
    assert part.found and 6 <= len(part.ids) < 24
    assert set(part.ids) <= set(full.ids)
    # the partial detection's points are those of the full one
    common = {i: p for i, p in zip(full.ids, full.points)}
    assert max(np.linalg.norm(common[i] - p) for i, p in zip(part.ids, part.points)) < 0.5


def test_unreadable_image(tmp_path, capsys):
    bad = tmp_path / "notes.png"
    bad.write_text("this is not an image")
    rc, _, err = run([str(bad), "--board", "chessboard:9x6:30mm", "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert "notes.png: not a readable image" in one_line_error(rc, err)


def test_missing_file(tmp_path, capsys):
    rc, _, err = run([str(tmp_path / "nope.png"), "--board", "chessboard:9x6:30mm", "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert "no such file" in one_line_error(rc, err)


def test_board_matches_no_image(tmp_path, capsys):
    paths = write_images(tmp_path / "imgs", [chessboard_image(tilt=t) for t in (0.0, 0.05, 0.1)])
    rc, _, err = run([*paths, "--board", "chessboard:7x4:30mm", "--detector", "classic", "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert "no 7x4 chessboard found in any of 3 images — check --board" in one_line_error(rc, err)


def test_too_few_usable_images(tmp_path, capsys):
    paths = write_images(tmp_path / "imgs", [chessboard_image(tilt=0.05), chessboard_image(tilt=-0.05)])
    rc, _, err = run([*paths, "--board", "chessboard:9x6:30mm", "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert "only 2 of 2 images show the 9x6 chessboard; at least 3 are needed" in one_line_error(rc, err)


def test_mixed_image_sizes(tmp_path, capsys):
    imgs = [chessboard_image(tilt=t) for t in (0.0, 0.05, 0.1)] + [chessboard_image(tilt=0.02, size=(800, 600))]
    paths = write_images(tmp_path / "imgs", imgs)
    rc, _, err = run([*paths, "--board", "chessboard:9x6:30mm", "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert "images of mixed sizes: 640x480, 800x600" in one_line_error(rc, err)


@pytest.mark.parametrize("spec,msg", [
    ("chessboard-9x6", "cannot read board 'chessboard-9x6'"),
    ("hexagons:9x6:30mm", "board type 'hexagons' is not one of"),
    ("chessboard:1x6:30mm", "needs at least 2x2 points"),
    ("charuco:7x5:30mm:40mm", "marker size smaller than its square size"),
])
def test_bad_board_spec(tmp_path, capsys, spec, msg):
    rc, _, err = run([str(tmp_path), "--board", spec, "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert msg in one_line_error(rc, err)


def test_bad_lensmodel_and_empty_folder(tmp_path, capsys):
    paths = write_images(tmp_path / "imgs", [chessboard_image()])
    rc, _, err = run([*paths, "--board", "chessboard:9x6:30mm", "--lensmodel", "fisheye9", "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert "unknown lens model 'fisheye9'" in one_line_error(rc, err)
    (tmp_path / "empty").mkdir()
    rc, _, err = run([str(tmp_path / "empty"), "--board", "chessboard:9x6:30mm", "-o", str(tmp_path / "c.cameramodel")], capsys)
    assert "folder holds no images" in one_line_error(rc, err)


def test_board_spec_parse_round_trip():
    for spec in ("chessboard:9x6:30mm", "circles:4x11:20mm", "acircles:4x11:20mm", "charuco:7x5:30mm:22mm:DICT_5X5_100"):
        from calib.boards import board_from_dict
        b = parse_board(spec)
        assert board_from_dict(b.to_dict()) == b
    with pytest.raises(FabScanError):
        parse_board("charuco:7x5:30mm:22mm:DICT_NOPE")
