"""`acquire import`: other scanners' frame folders into captures — rules, state, checks, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from acquire.capture import read_capture
from acquire.cli import main as acquire_main
from acquire.importer import FramePattern, angle_to_steps, import_frames, read_sidecar, stripe_rows
from calib.errors import FabScanError

W, H = 80, 60
COLOURS = {"red": (10, 15, 130), "green": (12, 130, 10), "blue": (130, 12, 15), "white": (110, 110, 110)}


def scene(seed: int = 0, board: bool = False) -> np.ndarray:
    """A BGR scene: grey with a little texture, or a black-and-white chessboard."""
    rng = np.random.default_rng(seed)
    img = np.full((H, W, 3), 70, np.uint8) + rng.integers(0, 6, (H, W, 3), dtype=np.uint8)
    if board:
        yy, xx = np.mgrid[0:H, 0:W]
        img[((yy // 10 + xx // 10) % 2) == 0] = 200
    return img


def with_stripe(img: np.ndarray, colour: str, col: int = 40) -> np.ndarray:
    out = img.astype(np.int32)
    out[:, col - 1:col + 2] += np.array(COLOURS[colour])
    return np.clip(out, 0, 255).astype(np.uint8)


def write(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)
    return path


def scan_folder(root: Path, n: int = 4, colour: str = "red", backgrounds: bool = True, step_deg: float = 4.5,
                texture: bool = True, ext: str = "png") -> Path:
    """A scanner's folder: laser_<angle>.png, bg_<angle>.png, tex_<angle>.png at n table angles."""
    for k in range(n):
        a = f"{k * step_deg:.1f}"
        s = scene(k)
        write(root / f"laser_{a}.{ext}", with_stripe(s, colour, 30 + 3 * k))
        if backgrounds:
            write(root / f"bg_{a}.{ext}", s)
        if texture:
            write(root / f"tex_{a}.{ext}", s)
    return root


SCAN_RULES = {"laser": ["laser_{angle}.png"], "background": ["bg_{angle}.png"], "texture": ["tex_{angle}.png"]}


def nothing_written(out: Path) -> None:
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


# ---------------------------------------------------------------- rules and state


def test_pattern_fields_and_regex():
    p = FramePattern.parse("laser", "scan/laser{laser}_{angle}deg_*.png")
    assert p.match("scan/laser1_33.75deg_x.png") == {"laser": "1", "turntable_angle_deg": "33.75"}
    assert p.match("scan/laser1_33.75deg_x.jpg") is None
    assert p.match("other/scan/laser1_33.75deg_x.png") is None  # the whole relative path
    assert p.match("scan/sub/laser1_3deg_x.png") is None  # * does not cross folders
    r = FramePattern.parse("laser", r"re:laser-(?!background)(?P<pose>.+)\.png")
    assert r.match("laser-0-255-x.png") == {"pose": "0-255-x"}
    assert r.match("laser-background-0.png") is None
    for bad, msg in [("laser_{stp}.png", "unknown field {stp}"), ("l_{step}_{step}.png", "appears twice"),
                     ("re:(?P<foo>x)", "unknown group"), ("re:(", "not a valid regular expression"),
                     ("laser_{step.png", "unbalanced")]:
        with pytest.raises(FabScanError, match=msg):
            FramePattern.parse("laser", bad)


def test_angle_to_steps_whole_steps_only():
    assert angle_to_steps("0.1125", 3200, "f") == 1
    assert angle_to_steps("-33.75", 3200, "f") == -300
    assert angle_to_steps("0.45", 3200, "f") == 4
    # printed with two decimals, 0.11 stands for [0.105, 0.115]°: 0.933-1.022 steps, so step 1
    assert angle_to_steps("0.11", 3200, "f") == 1
    # 0.2° is 1.78 steps at 3200 per revolution: no whole step, whatever the digits
    with pytest.raises(FabScanError, match=r"f: 0.2° is 1.7778 steps at 3200 steps per revolution"):
        angle_to_steps("0.2", 3200, "f")
    with pytest.raises(FabScanError, match="not a number of degrees"):
        angle_to_steps("x", 3200, "f")


def test_import_scan_folder(tmp_path):
    src = scan_folder(tmp_path / "src", n=4)
    write(tmp_path / "src" / "notes.png", scene(9))  # matches no rule: left out, said so
    out = tmp_path / "cap"
    s = import_frames(src, out, patterns=SCAN_RULES, steps_per_revolution=3200)
    cap = read_capture(out)
    assert cap.kind == "scan" and cap.image_size == (W, H)
    assert cap.turntable_steps_per_revolution == 3200
    assert cap.lasers == [{"id": 0, "steps_per_revolution": 3200, "colour": "red"}]
    pairs = list(cap.laser_pairs())
    assert [lf.turntable_step for lf, _ in pairs] == [0, 40, 80, 120]  # 4.5° = 40 of 3200 steps
    assert all(bg is not None and bg.turntable_step == lf.turntable_step for lf, bg in pairs)
    assert len(cap.frames_with_role("texture")) == 4
    # the files are the source's bytes, the names traceable
    files = json.loads((out / "capture.json").read_text())["import"]["files"]
    for f in cap.frames:
        assert (out / f.file).read_bytes() == (src / files[f.file]).read_bytes()
    assert files[pairs[1][0].file] == "laser_4.5.png"
    assert s.frames == 12 and s.roles["laser"].startswith("4 frames of laser 0 (red)")
    assert "turntable steps 0..120 (4 positions" in s.roles["laser"]
    assert any("match no rule" in n and "notes.png" in n for n in s.notes)
    assert any("red stripe found" in n for n in s.notes)
    assert oct((out).stat().st_mode & 0o777) != oct(0o700)  # an ordinary folder, not mkdtemp's


def test_jpeg_kept_and_decodes_the_same(tmp_path):
    src = scan_folder(tmp_path / "src", n=2, ext="jpg", texture=False)
    out = tmp_path / "cap"
    import_frames(src, out, patterns={"laser": ["laser_{angle}.jpg"], "background": ["bg_{angle}.jpg"]})
    cap = read_capture(out)
    files = json.loads((out / "capture.json").read_text())["import"]["files"]
    for f in cap.frames:
        assert f.file.endswith(".jpg")
        np.testing.assert_array_equal(cap.image(f), cv2.imread(str(src / files[f.file]), cv2.IMREAD_UNCHANGED))


def test_jpeg_with_exif_orientation_becomes_png_of_the_stored_pixels(tmp_path):
    Image = pytest.importorskip("PIL.Image")
    src = tmp_path / "src"
    src.mkdir()
    img = np.zeros((H, W, 3), np.uint8)
    img[:10, :20] = 255  # an asymmetric scene, so that the orientation shows
    for name, orient in (("a.jpg", 6), ("b.jpg", 1)):
        pil = Image.fromarray(img[:, :, ::-1])
        exif = pil.getexif()
        exif[0x0112] = orient
        pil.save(src / name, exif=exif, quality=95)
    out = tmp_path / "cap"
    s = import_frames(src, out, kind="camera-calibration", patterns={"board": ["*.jpg"]}, board="chessboard:9x6:10mm")
    cap = read_capture(out)
    names = [f.file for f in cap.frames]
    assert names == ["frames/000000.png", "frames/000001.jpg"]  # a.jpg rotated by EXIF: PNG; b.jpg as is
    np.testing.assert_array_equal(cap.image(cap.frames[0]), cv2.imread(str(src / "a.jpg"), cv2.IMREAD_UNCHANGED))
    assert cap.image(cap.frames[0]).shape[:2] == (H, W)  # the sensor's frame, EXIF orientation ignored
    assert any("EXIF orientation ignored" in n for n in s.notes)
    # camera-calibration views without any state: one pose each, in file order
    assert [f.pose for f in cap.frames] == [0, 1]


def test_sidecar_csv_and_toml(tmp_path):
    src = scan_folder(tmp_path / "src", n=2, texture=False)
    (tmp_path / "frames.csv").write_text(
        "file,role,turntable_angle_deg,laser\n"
        "laser_0.0.png,laser,0,1\nbg_0.0.png,background,0,\nlaser_4.5.png,laser,4.5,1\nbg_4.5.png,background,4.5,\n")
    import_frames(src, tmp_path / "a", sidecar=tmp_path / "frames.csv")
    ca = read_capture(tmp_path / "a")
    (tmp_path / "frames.toml").write_text("".join(
        f'[[frames]]\nfile = "{f}"\nrole = "{r}"\nturntable_step = {s}\n' + ("laser = 1\n" if r == "laser" else "")
        for f, r, s in [("laser_0.0.png", "laser", 0), ("bg_0.0.png", "background", 0),
                        ("laser_4.5.png", "laser", 40), ("bg_4.5.png", "background", 40)]))
    import_frames(src, tmp_path / "b", sidecar=tmp_path / "frames.toml")
    cb = read_capture(tmp_path / "b")
    assert [f.to_dict() for f in ca.frames] == [f.to_dict() for f in cb.frames]
    assert {(f.role, f.turntable_step, f.laser) for f in ca.frames} == {
        ("laser", 0, 1), ("background", 0, None), ("laser", 40, 1), ("background", 40, None)}
    assert ca.lasers[0]["id"] == 1
    # a sidecar that agrees with the patterns adds what the names do not say
    (tmp_path / "ids.csv").write_text("file,role,laser\nlaser_0.0.png,laser,1\nlaser_4.5.png,laser,1\n")
    import_frames(src, tmp_path / "c", patterns={"laser": ["laser_{angle}.png"], "background": ["bg_{angle}.png"]},
                  sidecar=tmp_path / "ids.csv")
    assert [f.to_dict() for f in read_capture(tmp_path / "c").frames] == [f.to_dict() for f in ca.frames]


def test_laser_on_only_and_board_from_laser(tmp_path):
    """A hand-held laser calibration with laser-on images only: the same file is a pose's board and laser frame."""
    src = tmp_path / "src"
    for k in range(3):
        write(src / f"view{k}.png", with_stripe(scene(k, board=True), "green", 20 + 10 * k))
    out = tmp_path / "cap"
    s = import_frames(src, out, kind="laser-calibration", patterns={"laser": ["view{pose}.png"]},
                      board="chessboard:7x5:10mm", board_from_laser=True, laser_colours="green")
    cap = read_capture(out)
    assert cap.laser_colour(0) == "green"
    pairs = list(cap.laser_pairs(require_background=False))
    assert [(lf.pose, bg) for lf, bg in pairs] == [(0, None), (1, None), (2, None)]
    boards = cap.frames_with_role("board")
    assert [(b.pose, b.file) for b in boards] == [(lf.pose, lf.file) for lf, _ in pairs]
    assert len(list((out / "frames").iterdir())) == 3  # one file each, under two roles
    assert any(n.startswith("laser-on only") for n in s.notes)
    with pytest.raises(Exception, match="no background frame"):
        list(cap.laser_pairs())


def test_stripe_colours_are_told_apart():
    """Each colour's stripe counts rows for itself only, with a background or without (a board's
    black and white squares count for no colour)."""
    for board in (False, True):
        bg = scene(3, board=board)
        for colour in ("red", "green", "blue"):
            rows = stripe_rows(with_stripe(bg, colour), None)
            assert rows[colour] == H and max(v for k, v in rows.items() if k != colour) == 0, (board, colour, rows)
        rows = stripe_rows(with_stripe(bg, "white"), bg)
        assert rows["white"] == H and rows["red"] == rows["green"] == rows["blue"] == 0
        rows = stripe_rows(with_stripe(bg, "red"), bg)
        assert rows["white"] == 0 and rows["red"] == H


def test_overwrite_replaces_a_capture(tmp_path):
    src = scan_folder(tmp_path / "src", n=3, texture=False)
    out = tmp_path / "cap"
    import_frames(src, out, patterns={"laser": ["laser_{angle}.png"], "background": ["bg_{angle}.png"]})
    with pytest.raises(FabScanError, match=r"cap: already holds a capture \(give --overwrite to replace it\)"):
        import_frames(src, out, patterns={"laser": ["laser_0.0.png"], "background": ["bg_0.0.png"]})
    assert len(read_capture(out).frames) == 6
    import_frames(src, out, patterns={"laser": ["laser_0.0.png"], "background": ["bg_0.0.png"]}, overwrite=True)
    assert len(read_capture(out).frames) == 2 and len(list((out / "frames").iterdir())) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap", "src"]


# ---------------------------------------------------------------- bad input: one line, nothing written


def _bad(tmp_path: Path, setup, match: str, **kwargs) -> None:
    src = tmp_path / "src"
    src.mkdir(exist_ok=True)
    setup(src)
    out = tmp_path / "out" / "cap"
    out.parent.mkdir(exist_ok=True)
    with pytest.raises(FabScanError, match=match) as e:
        import_frames(src, out, **kwargs)
    assert "\n" not in str(e.value)
    nothing_written(out)


def test_bad_file_matching_two_patterns(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=2),
         r"src/laser_0.0.png: matches both --laser-files 'laser_\{angle\}.png' and --texture-files '\*_0.0.png'",
         patterns={"laser": ["laser_{angle}.png"], "texture": ["*_0.0.png"]})


def test_bad_pattern_matching_nothing(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=2), r"--background-files 'back_\{angle\}.png' matches no file",
         patterns={"laser": ["laser_{angle}.png"], "background": ["back_{angle}.png"]})


def test_bad_sidecar_contradicting_the_file_name(tmp_path):
    def setup(s):
        scan_folder(s, n=2)
        (s.parent / "side.csv").write_text("file,role,turntable_step\nlaser_4.5.png,laser,41\n")
    _bad(tmp_path, setup, r"the file name by --laser-files 'laser_\{angle\}.png': angle 4.5° is step 40, but "
         r".*side.csv line 2 gives step 41 \(laser_4.5.png\)", patterns=SCAN_RULES, sidecar=tmp_path / "side.csv")


def test_bad_sidecar_role_contradicting_the_pattern(tmp_path):
    def setup(s):
        scan_folder(s, n=2)
        (s.parent / "side.csv").write_text("file,role\nlaser_4.5.png,background\n")
    _bad(tmp_path, setup, r"side.csv line 2: says laser_4.5.png is a background frame but its name matches "
         r"--laser-files 'laser_\{angle\}.png' \(role laser\)", patterns=SCAN_RULES, sidecar=tmp_path / "side.csv")


def test_bad_sidecar_naming_a_missing_file(tmp_path):
    def setup(s):
        scan_folder(s, n=2)
        (s.parent / "side.toml").write_text('[[frames]]\nfile = "laser_9.png"\nrole = "laser"\n')
    _bad(tmp_path, setup, r"side.toml frames\[0\]: file 'laser_9.png' is not an image in .*src",
         sidecar=tmp_path / "side.toml")


def test_bad_sidecar_columns(tmp_path):
    def setup(s):
        scan_folder(s, n=1)
        (s.parent / "side.csv").write_text("file,role,angle\nlaser_0.0.png,laser,0\n")
    _bad(tmp_path, setup, r"side.csv line 2: unknown column\(s\) angle", sidecar=tmp_path / "side.csv")


def test_bad_two_frames_same_role_and_state(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=2), r"src/laser_4.5.png|laser_4.5.png and laser_0.0.png are both laser "
         r"frames at turntable step 0, laser 0, laser step 0 \(--laser-files 'laser_\*.png'\)",
         patterns={"laser": ["laser_*.png"]})


def test_bad_laser_colour_absent(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=3, colour="red"),
         r"src/laser_0.0.png: laser 0 is declared green but its frames show a red stripe .*give --laser-colour red",
         patterns=SCAN_RULES, laser_colours="green")


def test_bad_laser_colour_absent_laser_on_only(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=3, colour="blue", backgrounds=False, texture=False),
         r"laser 0 is declared red but its frames show a blue stripe", patterns={"laser": ["laser_{angle}.png"]})


def test_bad_no_stripe_at_all(tmp_path):
    def setup(s):
        for k in range(2):
            write(s / f"laser_{k}.png", scene(k))
            write(s / f"bg_{k}.png", scene(k))
    _bad(tmp_path, setup, r"src/laser_0.png: no laser stripe found in the laser frames of laser 0",
         patterns={"laser": ["laser_{step}.png"], "background": ["bg_{step}.png"]})


def test_bad_unreadable_image(tmp_path):
    def setup(s):
        scan_folder(s, n=2)
        (s / "bg_4.5.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    _bad(tmp_path, setup, r"src/bg_4.5.png: not a readable image", patterns=SCAN_RULES)


def test_bad_mixed_sizes(tmp_path):
    def setup(s):
        scan_folder(s, n=2)
        write(s / "tex_4.5.png", cv2.resize(scene(1), (W // 2, H // 2)))
    _bad(tmp_path, setup, r"src/tex_4.5.png: is 40x30 px but bg_0.0.png is 80x60 px", patterns=SCAN_RULES)


def test_bad_16_bit_image(tmp_path):
    def setup(s):
        scan_folder(s, n=1)
        write(s / "bg_0.0.png", scene(0).astype(np.uint16) * 256)
    _bad(tmp_path, setup, r"src/bg_0.0.png: is a uint16 image; frames are 8-bit", patterns=SCAN_RULES)


def test_bad_empty_folder(tmp_path):
    _bad(tmp_path, lambda s: (s / "readme.txt").write_text("no images"), r"src: holds no image files",
         patterns=SCAN_RULES)


def test_bad_no_rules(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=1), r"give file-name patterns")


def test_bad_partial_backgrounds(tmp_path):
    def setup(s):
        scan_folder(s, n=3)
        (s / "bg_4.5.png").unlink()
    _bad(tmp_path, setup, r"src/laser_4.5.png|laser_4.5.png: laser frame at turntable step 40, laser step 0 has no "
         r"background frame, while 2 of 3 laser frames have one", patterns=SCAN_RULES)


def test_bad_angle_not_a_whole_step(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=2, step_deg=0.2), r"the file name by --(laser|background)-files "
         r"'(laser|bg)_\{angle\}.png': 0.2° is 1.7778 steps at 3200 steps per revolution", patterns=SCAN_RULES)


def test_bad_roles_for_the_kind(tmp_path):
    _bad(tmp_path, lambda s: scan_folder(s, n=1), r"tex_0.0.png: a laser-calibration capture has no texture frames",
         kind="laser-calibration", patterns=SCAN_RULES, board="chessboard:7x5:10mm")
    _bad(tmp_path, lambda s: None, r"a laser-calibration capture needs the board: give --board",
         kind="laser-calibration", patterns={"laser": ["laser_{angle}.png"], "background": ["bg_{angle}.png"]})
    _bad(tmp_path, lambda s: None, r"a laser-calibration capture needs board frames and none matched "
         r"\(give --board-files\)", kind="laser-calibration", board="chessboard:7x5:10mm",
         patterns={"laser": ["laser_{angle}.png"], "background": ["bg_{angle}.png"]})
    _bad(tmp_path, lambda s: write(s / "board_9.0.png", scene(9)),
         r"laser_0.0.png: laser frame at turntable step 0 has no board frame of its pose",
         kind="laser-calibration", board="chessboard:7x5:10mm",
         patterns={"laser": ["laser_{angle}.png"], "background": ["bg_{angle}.png"], "board": ["board_{angle}.png"]})
    _bad(tmp_path, lambda s: None, r"a background frame has no laser on, so it takes no laser id",
         patterns={"laser": ["laser_{angle}.png"], "background": ["bg_{laser}.{step}.png"]})


def test_bad_output_inside_source(tmp_path):
    src = scan_folder(tmp_path / "src", n=1)
    with pytest.raises(FabScanError, match="cannot be made inside the folder it imports"):
        import_frames(src, src / "cap", patterns=SCAN_RULES)
    assert not (src / "cap").exists()


def test_command_prints_one_line_and_exits_2(tmp_path, capsys):
    src = scan_folder(tmp_path / "src", n=2)
    out = tmp_path / "cap"
    rc = acquire_main(["import", str(src), "-o", str(out), "--laser-files", "laser_{angle}.png",
                       "--background-files", "bg_{angle}.png", "--laser-colour", "green"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("acquire import: error: ")
    assert "declared green" in err
    nothing_written(out)
    rc = acquire_main(["import", str(src), "-o", str(out), "--laser-files", "laser_{angle}.png",
                       "--background-files", "bg_{angle}.png", "--texture-files", "tex_{angle}.png",
                       "--steps-per-revolution", "400", "--laser-colour", "0=red"])
    text = capsys.readouterr().out
    assert rc == 0
    assert text.splitlines()[0].startswith(f"imported 6 frames (6 files) into {out}: a scan capture, 80x60 px")
    assert "  laser: 2 frames of laser 0 (red), turntable steps 0..5 (2 positions" in text
    assert [f.turntable_step for f in read_capture(out).frames_with_role("laser")] == [0, 5]


def test_read_sidecar_rows(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("file, role, pose\na.png, board, 3\nb.png, laser,\n")
    assert read_sidecar(p) == [(f"{p} line 2", {"file": "a.png", "role": "board", "pose": "3"}),
                               (f"{p} line 3", {"file": "b.png", "role": "laser"})]
    p.write_text("file,role\na.png,lazer\n")
    with pytest.raises(FabScanError, match="role 'lazer' is not one of"):
        read_sidecar(p)


def test_index_field_numbers_frames(tmp_path):
    """A scanner that numbers its frames: frame n at n × --index-degrees, exactly a whole step or refused."""
    src = tmp_path / "src"
    for k in range(3):
        write(src / f"img_{k:04d}.png", with_stripe(scene(k), "green", 30 + k))
    import_frames(src, tmp_path / "a", patterns={"laser": ["img_{index}.png"]}, index_degrees="1.125",
                  laser_colours="green")
    assert [f.turntable_step for f in read_capture(tmp_path / "a").frames] == [0, 10, 20]
    with pytest.raises(FabScanError, match=r"frame 1 × 1.1° is 9.7778 steps at 3200 steps per revolution"):
        import_frames(src, tmp_path / "b", patterns={"laser": ["img_{index}.png"]}, index_degrees="1.1",
                      laser_colours="green")
    with pytest.raises(FabScanError, match=r"the \{index\} field needs --index-degrees"):
        import_frames(src, tmp_path / "b", patterns={"laser": ["img_{index}.png"]}, laser_colours="green")
    nothing_written(tmp_path / "b")


def test_round_trip_of_a_simulated_scan(tmp_path):
    """A simulated scan, saved as another scanner would (no capture.json, names with angles, in folders),
    imports to the same frame records and reconstructs to the very same points."""
    import trimesh

    from acquire.sim import simulate_capture
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    orig = tmp_path / "orig"
    simulate_capture("scan", orig, preset="small", seed=3, scan_positions=8, laser_frames="colour")
    cap = read_capture(orig)
    folder = {"laser": "laser", "background": "off", "texture": "color"}
    for f in cap.frames:
        angle = f.turntable_step * 360.0 / cap.turntable_steps_per_revolution
        dst = tmp_path / "foreign" / folder[f.role] / f"{angle:07.3f}deg.png"
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes((orig / f.file).read_bytes())
    s = import_frames(tmp_path / "foreign", tmp_path / "imported", patterns={
        "laser": ["laser/{angle}deg.png"], "background": ["off/{angle}deg.png"], "texture": ["color/{angle}deg.png"]})
    got = read_capture(tmp_path / "imported")
    state = lambda c: sorted((f.role, f.turntable_step, f.laser, f.laser_step, f.laser_on) for f in c.frames)
    assert state(got) == state(cap) and got.image_size == cap.image_size
    assert any("red stripe found" in n for n in s.notes)
    opts = ReconstructOptions(mesh=False, progress=False, workers=1)
    rig = orig / "truth" / "rig.json"
    a = reconstruct_capture(orig, rig, tmp_path / "out_orig", opts)
    b = reconstruct_capture(tmp_path / "imported", rig, tmp_path / "out_imported", opts)
    pa = np.asarray(trimesh.load(a.points_path, process=False).vertices)
    pb = np.asarray(trimesh.load(b.points_path, process=False).vertices)
    assert len(pa) > 500
    np.testing.assert_array_equal(np.sort(pa, axis=0), np.sort(pb, axis=0))


def test_green_laser_on_only_jpeg_folder(tmp_path):
    """The issue's other scanner, simulated: a green laser, no laser-off frames, numbered JPEGs. The import
    finds the green stripe (and refuses "red"), and the capture reconstructs on the true cone about as the
    simulator's own PNG capture does (medians and 90th percentiles: a few gross points of the laser-on-only
    extraction, in both, are the extraction's business, not the import's)."""
    import trimesh

    from acquire.sim import simulate_capture
    from acquire.sim.objects import load_object, surface_distance
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    repo = Path(__file__).parents[2]
    text = (repo / "datasets" / "scenes" / "cone.toml").read_text()
    text = text.replace('file = "../objects/cone.toml"', f'file = "{repo / "datasets" / "objects" / "cone.toml"}"')
    text = text.replace("[[lasers]]\nid = 0\n", '[[lasers]]\nid = 0\ncolour = "green"\n')
    (tmp_path / "green.toml").write_text(text)
    orig = tmp_path / "orig"
    simulate_capture("scan", orig, scene=tmp_path / "green.toml", preset="small", seed=5, scan_positions=4,
                     laser_frames="colour", background_frames=False, texture=False)
    cap = read_capture(orig)
    assert not cap.frames_with_role("background")
    (tmp_path / "foreign").mkdir()
    for f in cap.frames_with_role("laser"):
        n = f.turntable_step * 4 // cap.turntable_steps_per_revolution
        assert cv2.imwrite(str(tmp_path / "foreign" / f"img_{n:04d}.jpg"), cv2.imread(str(orig / f.file)),
                           [cv2.IMWRITE_JPEG_QUALITY, 95])
    rules = {"laser": ["img_{index}.jpg"]}
    with pytest.raises(FabScanError, match=r"img_0000.jpg: laser 0 is declared red but its frames show a green "
                                           r"stripe .*give --laser-colour green"):
        import_frames(tmp_path / "foreign", tmp_path / "imported", patterns=rules, index_degrees=90)
    s = import_frames(tmp_path / "foreign", tmp_path / "imported", patterns=rules, index_degrees=90,
                      laser_colours="green")
    assert any(n.startswith("laser-on only") for n in s.notes)
    got = read_capture(tmp_path / "imported")
    assert [f.turntable_step for f in got.frames] == [f.turntable_step for f in cap.frames_with_role("laser")]
    assert got.laser_colour(0) == "green" and all(f.file.endswith(".jpg") for f in got.frames)
    doc = json.loads((orig / "truth" / "object.json").read_text())
    obj = load_object(doc["object"]["source"])
    rms = {}
    for name, capture in (("imported JPEG", tmp_path / "imported"), ("original PNG", orig)):
        res = reconstruct_capture(capture, orig / "truth" / "rig.json", tmp_path / f"out {name}",
                                  ReconstructOptions(mesh=False, progress=False, workers=1))
        p = np.asarray(trimesh.load(res.points_path, process=False).vertices)
        d = surface_distance(obj, (p - np.array(doc["t_table_object"])) @ np.array(doc["R_table_object"]))
        d = np.abs(d)
        rms[name] = (len(p), float(np.sqrt(np.mean(d**2))), float(np.median(d)), float(np.percentile(d, 90)))
    print("green laser-on-only: " + ", ".join(f"{k} {n} points, {r:.3f} mm RMS, median {m:.3f}, 90th percentile "
                                              f"{q:.3f} from the true cone" for k, (n, r, m, q) in rms.items()))
    # the import loses nothing but what JPEG's compression (quality 95) costs the extraction
    (n_jpg, _, med_jpg, p90_jpg), (n_png, *_) = rms["imported JPEG"], rms["original PNG"]
    assert n_jpg > 0.8 * n_png and med_jpg < 0.1 and p90_jpg < 0.3
