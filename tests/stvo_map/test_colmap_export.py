"""COLMAP export read back with pycolmap: poses, intrinsics, tracks and reprojection errors."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pycolmap
import pytest

from stvo.errors import InputError
from stvo_map.export.colmap import read_colmap_poses, write_colmap
from stvo.geom.pinhole import invert_poses


def _subset(kfs, n=8):
    return kfs.select(np.arange(n))


def test_colmap_model_reads_back(tmp_path, synth_scene):
    kfs = _subset(synth_scene.kfs)
    out = tmp_path / "colmap"
    write_colmap(out, kfs)
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == len(kfs) and rec.num_reg_images() == len(kfs)
    fx, fy, cx, cy = kfs.intrinsics[0]
    H, W = kfs.image_size
    by_name = {im.name: im for im in rec.images.values()}
    for k, fi in enumerate(kfs.frame_index):
        im = by_name[f"{fi:06d}.png"]
        cam = rec.cameras[im.camera_id]
        assert cam.model == pycolmap.CameraModelId.PINHOLE and (cam.width, cam.height) == (W, H)
        np.testing.assert_allclose(cam.params, [fx, fy, cx + 0.5, cy + 0.5])  # COLMAP centres = OpenCV + 0.5
        T_cw = np.eye(4)
        T_cw[:3, :4] = im.cam_from_world().matrix()
        np.testing.assert_allclose(T_cw, invert_poses(kfs.T_wc[k]), atol=1e-9)  # every pose equals the input
        img = cv2.imread(str(out / "images" / im.name))
        np.testing.assert_array_equal(img, kfs.images[k])
    assert rec.num_points3D() > 1000

    # reprojection errors computed here from the read-back model (independent of pycolmap's own)
    errs, track_len, point_err = [], [], []
    for pid, p in rec.points3D.items():
        track_len.append(p.track.length())
        n0 = len(errs)
        for el in p.track.elements:
            im = rec.images[el.image_id]
            cam = rec.cameras[im.camera_id]
            X = im.cam_from_world().matrix() @ np.append(p.xyz, 1.0)
            f_x, f_y, c_x, c_y = cam.params
            uv = np.array([f_x * X[0] / X[2] + c_x, f_y * X[1] / X[2] + c_y])
            errs.append(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy))
            assert im.points2D[el.point2D_idx].point3D_id == pid
        point_err.append(np.mean(errs[n0:]))
    errs = np.asarray(errs)
    print(f"\nCOLMAP export: {rec.num_points3D()} points, mean track {np.mean(track_len):.2f}, "
          f"reprojection error mean {errs.mean():.3f} px, max {errs.max():.3f} px")
    assert min(track_len) >= 2
    assert errs.mean() < 1.0
    # pycolmap's own number: the mean over points of each point's mean error
    assert rec.compute_mean_reprojection_error() == pytest.approx(np.mean(point_err), rel=1e-3)
    # read_colmap_poses gives back the camera-to-world poses
    poses = read_colmap_poses(out / "sparse" / "0")
    for k, fi in enumerate(kfs.frame_index):
        np.testing.assert_allclose(poses[f"{fi:06d}.png"], kfs.T_wc[k], atol=1e-9)


def test_colmap_export_without_overlap_is_an_error(tmp_path, synth_scene):
    kfs = _subset(synth_scene.kfs, 3)
    T = kfs.T_wc.copy()
    T[:, 0, 3] += 100.0 * np.arange(3)  # keyframes 100 m apart: no point is seen twice
    with pytest.raises(InputError, match="two keyframes"):
        write_colmap(tmp_path / "colmap", replace(kfs, T_wc=T))
    assert not (tmp_path / "colmap").exists()
