"""Folders and videos as phones write them: EXIF orientation (all 8), HEIC through pillow-heif,
video rotation metadata, mixed sizes after orientation, natural order of phone names, the EXIF
focal length and the guess's note."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps

from stvo.data import open_input
from stvo.data.calib import DEFAULT_FOCAL_FACTOR
from stvo.data.exif import (EXIF_IFD_TAG, FOCAL_35MM_TAG, FOCAL_LENGTH_TAG, FOCAL_PLANE_UNIT_TAG,
                            FOCAL_PLANE_X_RES_TAG, ORIENTATION_TAG, apply_orientation, read_meta, read_upright)
from stvo.errors import InputError

H0, W0 = 96, 128  # stored (landscape) size of the test photos


def _pattern(h=H0, w=W0, seed=0) -> np.ndarray:
    """RGB blocks of 16 px (survive JPEG) with a distinct colour per block: any flip or turn shows."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8)
    return np.kron(blocks, np.ones((16, 16, 1), np.uint8))


def _exif(orientation=None, f35=None, focal_mm=None, res_px_per_unit=None, unit=None) -> bytes:
    ex = Image.Exif()
    if orientation is not None:
        ex[ORIENTATION_TAG] = orientation
    sub = {}
    if f35 is not None:
        sub[FOCAL_35MM_TAG] = f35
    if focal_mm is not None:
        sub[FOCAL_LENGTH_TAG] = focal_mm
    if res_px_per_unit is not None:
        sub[FOCAL_PLANE_X_RES_TAG] = res_px_per_unit
        sub[FOCAL_PLANE_UNIT_TAG] = unit
    if sub:
        ex.get_ifd(EXIF_IFD_TAG).update(sub)
    return ex.tobytes()


def _save_jpg(path, rgb, **exif):
    Image.fromarray(rgb).save(path, quality=95, exif=_exif(**exif))


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_matches_pillow(tmp_path, orientation):
    """Every EXIF orientation: the upright pixels equal Pillow's ``exif_transpose`` (reference)."""
    rgb = _pattern()
    _save_jpg(tmp_path / "a.jpg", rgb, orientation=orientation)
    meta = read_meta(tmp_path / "a.jpg")
    assert meta.orientation == orientation and meta.stored_size == (W0, H0)
    with Image.open(tmp_path / "a.jpg") as im:
        ref = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    got = read_upright(tmp_path / "a.jpg")[..., ::-1]  # BGR -> RGB
    assert got.shape == ref.shape
    assert meta.size == (ref.shape[1], ref.shape[0])
    # same JPEG decoded by OpenCV and Pillow: a few grey levels apart at most; a wrong turn of random
    # colour blocks is ~85 (the mean difference of independent uniform levels); JPEG's 4:2:0 chroma ~5
    assert np.abs(got.astype(int) - ref).mean() < 3.0
    # and against the source pattern turned by hand (numpy): orientation 6 = 90 degrees clockwise
    if orientation == 6:
        assert np.abs(got.astype(int) - np.rot90(rgb, k=-1)).mean() < 10.0


def test_apply_orientation_is_exact_on_arrays():
    """On an array, orientations 3, 6 and 8 are numpy's exact turns; 2 and 4 flips; 5 the transpose."""
    a = np.arange(12).reshape(3, 4)
    assert np.array_equal(apply_orientation(a, 1), a)
    assert np.array_equal(apply_orientation(a, 2), a[:, ::-1])
    assert np.array_equal(apply_orientation(a, 3), np.rot90(a, 2))
    assert np.array_equal(apply_orientation(a, 4), a[::-1])
    assert np.array_equal(apply_orientation(a, 5), a.T)
    assert np.array_equal(apply_orientation(a, 6), np.rot90(a, -1))
    assert np.array_equal(apply_orientation(a, 7), np.rot90(a, 2).T)
    assert np.array_equal(apply_orientation(a, 8), np.rot90(a, 1))


def test_portrait_folder_is_upright_with_upright_intrinsics(tmp_path):
    """Landscape-stored JPGs tagged Orientation 6 (a phone held upright): the frames are portrait,
    the guessed camera is the portrait one's (principal point at the portrait centre)."""
    rgbs = [_pattern(seed=i) for i in range(3)]
    for i, rgb in enumerate(rgbs):
        _save_jpg(tmp_path / f"IMG_{i}.jpg", rgb, orientation=6)
    src = open_input(tmp_path)
    assert src.native_size == (H0, W0) and src.image_size == (H0, W0)  # (W, H): portrait
    assert src.intrinsics_source == "guess" and src.intrinsics_guessed
    f = DEFAULT_FOCAL_FACTOR * W0
    np.testing.assert_allclose(src.native_intrinsics, [f, f, (H0 - 1) / 2, (W0 - 1) / 2])
    frame = src[1]
    assert frame.image.shape == (W0, H0, 3)
    assert np.abs(frame.image[..., ::-1].astype(int) - np.rot90(rgbs[1], k=-1)).mean() < 10.0


def test_mixed_sizes_after_orientation_one_line_exit_2(tmp_path):
    """Same stored size, one photo turned by its tag: different upright sizes -> one line naming
    both files and sizes, exit 2 from the CLI."""
    from stvo_map.cli import main

    _save_jpg(tmp_path / "IMG_1.jpg", _pattern(), orientation=1)
    _save_jpg(tmp_path / "IMG_2.jpg", _pattern(), orientation=8)
    with pytest.raises(InputError) as e:
        open_input(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg
    assert f"IMG_1.jpg is {W0}x{H0}" in msg and f"IMG_2.jpg is {H0}x{W0}" in msg and "orientation 8" in msg
    assert main(["run", str(tmp_path), "--out", str(tmp_path / "out"), "--quiet"]) == 2


def test_natural_order_of_phone_names(tmp_path):
    """IMG_4831_9 before IMG_4831_10 (a plain sort puts 10 first)."""
    names = [f"IMG_4831_{i}.jpg" for i in (10, 0, 9, 1, 2, 11, 100)]
    for n in names:
        _save_jpg(tmp_path / n, _pattern(h=32, w=32))
    src = open_input(tmp_path)
    assert [p.name for p in src.files] == [f"IMG_4831_{i}.jpg" for i in (0, 1, 2, 9, 10, 11, 100)]
    assert sorted(names)[1] == "IMG_4831_1.jpg" and sorted(names)[2] == "IMG_4831_10.jpg"  # what a plain sort does


def test_heic_round_trip_and_orientation(tmp_path):
    """A HEIC written by pillow-heif reads back close to its source (lossy HEVC); one tagged
    Orientation 6 comes back turned clockwise (libheif applies it, pillow-heif reports 1)."""
    import pillow_heif  # a dependency: the writer of the test files, and the reader's decoder

    pillow_heif.register_heif_opener()
    y, x = np.mgrid[0:H0, 0:W0]
    rgb = np.stack([x * 2, y * 2, (x + y) % 256], -1).astype(np.uint8)  # smooth: HEVC keeps it closely
    Image.fromarray(rgb).save(tmp_path / "IMG_0.heic", quality=95)
    Image.fromarray(rgb).save(tmp_path / "IMG_1.heic", quality=95, exif=_exif(orientation=6))
    a = read_upright(tmp_path / "IMG_0.heic")[..., ::-1]
    assert a.shape == (H0, W0, 3)
    assert np.abs(a.astype(int) - rgb).mean() < 4.0  # 4:2:0 HEVC at quality 95
    b = read_upright(tmp_path / "IMG_1.heic")[..., ::-1]
    assert b.shape == (W0, H0, 3) and np.abs(b.astype(int) - np.rot90(rgb, k=-1)).mean() < 4.0
    # a folder of HEICs opens (here of mixed upright sizes: the one line names them)
    with pytest.raises(InputError, match=f"IMG_0.heic is {W0}x{H0} but IMG_1.heic is {H0}x{W0}"):
        open_input(tmp_path)
    (tmp_path / "IMG_0.heic").unlink()
    src = open_input(tmp_path)
    assert src.image_size == (H0, W0) and src[0].image.shape == (W0, H0, 3)


# ---- video rotation --------------------------------------------------------------------------
def _set_mp4_rotation(path, degrees_cw: int, w: int, h: int) -> None:
    """Write a display matrix into the MP4 track header (ISO/IEC 14496-12 'tkhd', as phones do):
    the player turns the stored ``w x h`` frames by ``degrees_cw`` clockwise."""
    data = bytearray(path.read_bytes())
    i = data.find(b"tkhd")
    assert i > 0 and data[i + 4] == 0  # version 0 header: the matrix is 40 bytes after the flags
    one = 1 << 16  # 16.16 fixed point
    a, b, c, d, tx, ty = {90: (0, one, -one, 0, h, 0), 180: (-one, 0, 0, -one, w, h),
                          270: (0, -one, one, 0, 0, w)}[degrees_cw]
    m = i + 4 + 40
    data[m:m + 36] = struct.pack(">9i", a, b, 0, c, d, 0, tx << 16 if tx else 0, ty << 16 if ty else 0, 1 << 30)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("degrees", [90, 180, 270])
def test_rotated_video_frames_come_out_upright(tmp_path, degrees):
    rgb = [_pattern(seed=i) for i in range(4)]
    path = tmp_path / "clip.mp4"
    vw = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (W0, H0))
    assert vw.isOpened()
    for f in rgb:
        vw.write(f[..., ::-1].copy())
    vw.release()
    _set_mp4_rotation(path, degrees, W0, H0)
    src = open_input(path)
    turned = [np.rot90(f, k=-degrees // 90) for f in rgb]  # clockwise
    assert src.rotation == degrees
    assert src.image_size == (turned[0].shape[1], turned[0].shape[0])
    got = list(src)
    assert len(got) == 4
    for fr, ref in zip(got, turned):
        assert np.abs(fr.image[..., ::-1].astype(int) - ref).mean() < 6.0  # mp4v is lossy
    assert np.abs(src[2].image[..., ::-1].astype(int) - turned[2]).mean() < 6.0  # random access too
    f = DEFAULT_FOCAL_FACTOR * W0
    assert src.intrinsics_source == "guess" and np.isclose(src.native_intrinsics[0], f)


# ---- EXIF focal length -------------------------------------------------------------------------
def test_exif_35mm_focal_sets_the_intrinsics(tmp_path):
    """FocalLengthIn35mmFilm 26 mm on a 128 px wide image: f = 26 / 36 * 128 px, principal point at
    the centre, source 'exif', the note says so."""
    for i in range(2):
        _save_jpg(tmp_path / f"{i}.jpg", _pattern(seed=i), f35=26)
    src = open_input(tmp_path)
    f = 26.0 / 36.0 * W0
    assert src.intrinsics_source == "exif" and not src.intrinsics_guessed
    np.testing.assert_allclose(src.native_intrinsics, [f, f, (W0 - 1) / 2, (H0 - 1) / 2])
    assert src.exif_focal_px == pytest.approx(f)
    assert src.intrinsics_note == f"intrinsics: EXIF 35 mm focal 26 mm -> fx {f:.0f} px"
    # a calibration file wins over EXIF, and EXIF is still reported
    (tmp_path / "calib.txt").write_text("100 100 63.5 47.5\n")
    src = open_input(tmp_path)
    assert src.intrinsics_source == "calib file" and src.native_intrinsics[0] == 100
    assert src.exif_focal_px == pytest.approx(f)


def test_exif_focal_plane_resolution(tmp_path):
    """FocalLength 4.2 mm with FocalPlaneXResolution 25 px per mm (unit 4): f = 105 px; in
    pixels per inch (unit 2): the same sensor, 635 px/inch."""
    _save_jpg(tmp_path / "a.jpg", _pattern(), focal_mm=4.2, res_px_per_unit=25.0, unit=4)
    _save_jpg(tmp_path / "b.jpg", _pattern(), focal_mm=4.2, res_px_per_unit=635.0, unit=2)
    from stvo.data.exif import exif_focal_px

    for name in ("a.jpg", "b.jpg"):
        f, why = exif_focal_px(read_meta(tmp_path / name))
        assert f == pytest.approx(105.0) and "EXIF focal 4.2 mm" in why
    # an implausible tag (a 1 mm '35 mm equivalent': a 174 degree view) is ignored
    _save_jpg(tmp_path / "c.jpg", _pattern(), f35=1)
    assert exif_focal_px(read_meta(tmp_path / "c.jpg")) is None


def test_shared_iphone_capture_order_and_guess(shared_data):
    """The shared iPhone frames: natural order IMG_4831_0, 1, 2, ... 63, no EXIF, so the guess
    (with its warning line) and landscape 1920x1080 frames."""
    folder = shared_data / "captures" / "iphone_box" / "images"
    src = open_input(folder, end=3)
    names = [p.name for p in src.files]
    assert names[:3] == ["IMG_4831_0.jpg", "IMG_4831_1.jpg", "IMG_4831_2.jpg"] and names[-1] == "IMG_4831_63.jpg"
    assert src.native_size == (1920, 1080) and src.intrinsics_source == "guess"
    assert "guessed fx = fy = 1.2 x 1920 = 2304 px" in src.intrinsics_note
    assert src[0].image.shape == (1080, 1920, 3)
