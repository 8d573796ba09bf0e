"""Dataset readers on the shared real data (KITTI, TartanAir, EuRoC) and on TUM / ETH3D fixtures."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.data import open_input
from stvo.data.detect import detect_format
from stvo.data.trajectory_io import read_kitti, write_tum
from stvo.errors import InputError

KITTI_K = [707.0912, 707.0912, 601.8873, 183.1104]  # P0 of sequences 06 / 07 (their calib.txt)


@pytest.mark.parametrize("seq,count", [("06", 51), ("07", 160)])
def test_kitti(shared_data, seq, count):
    path = shared_data / "kitti" / "sequences" / seq
    assert detect_format(path) == "kitti"
    src = open_input(path, crop_multiple=1)
    assert src.name == "kitti" and len(src) == count
    assert src.native_size == (1226, 370) and src.image_size == (1226, 370)
    assert np.allclose(src.native_intrinsics, KITTI_K) and np.allclose(src.intrinsics, KITTI_K)
    ts, T = src.ground_truth()
    assert len(ts) == count
    assert np.array_equal(T, read_kitti(shared_data / "kitti" / "poses" / f"{seq}.txt"))  # camera 0: as on disk
    assert np.allclose(ts, np.loadtxt(path / "times.txt"))
    f = src[count - 1]
    assert f.image.shape == (370, 1226, 3) and np.array_equal(f.image[..., 0], f.image[..., 2])  # grey -> 3 ch
    assert np.array_equal(f.T_wc, T[-1])
    # DROID-style working resolution: half size, cropped to multiples of 8, exact intrinsics
    half = open_input(path, resize=(613, 185), stride=10)
    assert half.image_size == (608, 184) and len(half) == (count + 9) // 10
    fx, fy, cx, cy = half.intrinsics
    assert np.isclose(fx, 707.0912 / 2) and np.isclose(cx, (601.8873 + 0.5) / 2 - 0.5)
    assert np.allclose(half.ground_truth()[1], T[::10])


def test_kitti_camera_offset_is_k_inverse_p4(shared_data):
    """P2 of sequence 07 (its calib.txt has P2 though image_2 is not shipped): t = K^-1 p4, by hand."""
    from stvo.data.kitti import camera_offset, read_kitti_calib

    P2 = read_kitti_calib(shared_data / "kitti" / "sequences" / "07" / "calib.txt")["P2"]
    fx, cx, p0 = 7.070912e02, 6.018873e02, 4.688783e01  # P2 row 0: fx 0 cx p0
    fy, cy, p1 = 7.070912e02, 1.831104e02, 1.178601e-01  # P2 row 1: 0 fy cy p1
    p2 = 6.203223e-03  # P2 row 2: 0 0 1 p2
    tz = p2  # back substitution through the upper-triangular K
    expected = np.array([(p0 - cx * tz) / fx, (p1 - cy * tz) / fy, tz])
    assert np.abs(camera_offset(P2) - expected).max() < 1e-15
    assert np.abs(P2[:, :3] @ camera_offset(P2) - P2[:, 3]).max() < 1e-12  # P = K [I | t]
    assert np.array_equal(camera_offset(read_kitti_calib(shared_data / "kitti" / "sequences" / "07" / "calib.txt")["P0"]),
                          np.zeros(3))


def test_kitti_camera2_ground_truth(shared_data, tmp_path):
    """Camera 2 poses = camera-0 poses of poses/NN.txt moved by t = K^-1 p4: T_wc2 = T_wc0 [I | -t]."""
    seq07 = shared_data / "kitti" / "sequences" / "07"
    seq = tmp_path / "sequences" / "07"
    (seq / "image_2").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    (seq / "calib.txt").write_text((seq07 / "calib.txt").read_text())
    n = 3
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    for i in range(n):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), np.full((40, 64, 3), 40 * i, np.uint8))
    lines = (shared_data / "kitti" / "poses" / "07.txt").read_text().splitlines()[:n]
    (tmp_path / "poses" / "07.txt").write_text("\n".join(lines) + "\n")
    T0 = read_kitti(tmp_path / "poses" / "07.txt")
    src = open_input(seq, crop_multiple=1)
    assert src.name == "kitti" and len(src) == n
    P2 = np.array([float(x) for x in (seq07 / "calib.txt").read_text().splitlines()[2].split()[1:]]).reshape(3, 4)
    t = np.array([(P2[0, 3] - P2[0, 2] * P2[2, 3]) / P2[0, 0], (P2[1, 3] - P2[1, 2] * P2[2, 3]) / P2[1, 1], P2[2, 3]])
    T2 = src.ground_truth()[1]
    assert np.array_equal(T2[:, :3, :3], T0[:, :3, :3])  # rectified: same orientation
    # camera 2's centre is camera 0's centre moved by -t in camera 0's axes (about 6 cm to the left)
    assert np.abs(T2[:, :3, 3] - (T0[:, :3, 3] - np.einsum("nij,j->ni", T0[:, :3, :3], t))).max() < 1e-12
    # and a world point maps into camera 2 as its camera-0 coordinates plus t
    Xw = np.array([1.0, -0.5, 8.0, 1.0])
    x0 = np.linalg.inv(T0) @ Xw
    x2 = np.linalg.inv(T2) @ Xw
    assert np.abs(x2[:, :3] - (x0[:, :3] + t)).max() < 1e-9


def _photo_error(fi, fj, K, T_i, T_j):
    """Median |grey_i - grey_j(warp)| warping frame i into j with depth_i and the poses."""
    h, w = fi.depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = fi.depth
    X = np.stack([(u - K[2]) / K[0] * z, (v - K[3]) / K[1] * z, z, np.ones_like(z)], -1)
    Xj = X @ (np.linalg.inv(T_j) @ T_i).T
    zj = Xj[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uj = (K[0] * Xj[..., 0] / zj + K[2]).astype(np.float32)
        vj = (K[1] * Xj[..., 1] / zj + K[3]).astype(np.float32)
    gi = cv2.cvtColor(fi.image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gj = cv2.cvtColor(fj.image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    s = cv2.remap(gj, uj, vj, cv2.INTER_LINEAR)
    ok = (zj > 0.1) & (uj >= 0) & (uj <= w - 1) & (vj >= 0) & (vj <= h - 1) & (z > 0)
    return float(np.median(np.abs(s - gi)[ok])), float(ok.mean())


def test_tartanair_depth_and_ned_conversion(shared_data):
    path = shared_data / "tartanair" / "P000_320x240"
    assert detect_format(path) == "tartanair"
    src = open_input(path)
    assert len(src) == 100 and src.image_size == (320, 240)
    assert np.allclose(src.intrinsics, [160, 160, 160, 120])  # TartanAir's camera, halved for 320x240
    f = src[10]
    assert f.depth.shape == (240, 320) and f.depth.dtype == np.float32
    assert np.allclose(f.depth, np.load(path / "depth_left" / "000010_left_depth.npy"))
    ts, T = src.ground_truth()
    assert len(ts) == 100
    for i, j in ((10, 20), (50, 58), (80, 84)):
        err, overlap = _photo_error(src[i], src[j], src.intrinsics, T[i], T[j])
        still, _ = _photo_error(src[i], src[j], src.intrinsics, T[i], T[i])
        assert overlap > 0.5 and err < 10 and err < 0.6 * still  # photo-consistent, and motion matters
    # the raw NED poses used as if they were OpenCV poses do not warp correctly
    from stvo.data.tartanair import opencv_to_ned

    Ti, Tj = opencv_to_ned(T[[10, 20]])
    err_raw, overlap_raw = _photo_error(src[10], src[20], src.intrinsics, Ti, Tj)
    assert overlap_raw < 0.3 or err_raw > 10
    # world frame: NED down (gravity) became +y: the camera's down axis points along world +y
    assert np.all(T[:, 1, 1] > 0.5)


def test_euroc(shared_data):
    path = shared_data / "euroc" / "V1_01_easy_micro"
    assert detect_format(path) == "euroc"
    src = open_input(path, crop_multiple=1)
    assert len(src) == 40 and src.native_size == (752, 480)
    assert np.allclose(src.native_intrinsics, [458.654, 457.296, 367.215, 248.375])  # sensor.yaml
    assert np.allclose(src.distortion, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    raw = open_input(path, crop_multiple=1, undistort=False)
    a, b = src[0].image.astype(int), raw[0].image.astype(int)
    assert src.undistorts and np.abs(a - b).mean() > 5  # undistortion changes the image
    assert np.array_equal(raw[0].image[..., 0], cv2.imread(str(raw.files[0]), cv2.IMREAD_GRAYSCALE))
    # timestamps: file names in ns
    assert np.allclose(src.timestamps[0], 1403715273.262142976)
    ts, T = src.ground_truth()
    assert len(ts) == 40  # ground truth for every frame
    # independent check of camera = T_WB * T_BS with the first GT row (at the first frame's time)
    gt = np.loadtxt(path / "groundtruth_tum.txt")
    k = np.argmin(np.abs(gt[:, 0] - ts[0]))
    assert abs(gt[k, 0] - ts[0]) < 1e-3
    T_WB = np.eye(4)
    T_WB[:3, :3] = Rotation.from_quat(gt[k, 4:8]).as_matrix()
    T_WB[:3, 3] = gt[k, 1:4]
    T_BS = np.array([0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
                     0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
                     -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
                     0.0, 0.0, 0.0, 1.0]).reshape(4, 4)
    assert np.abs(T[0] - T_WB @ T_BS).max() < 1e-3


def _write_tum_like(root, n=6, eth3d=False, h=48, w=64):
    """A TUM RGB-D (or ETH3D SLAM) sequence in its exact layout, with known depth and poses."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    t_rgb = 1305031102.175304 + np.arange(n) / 30.0
    t_depth = t_rgb + 0.004  # depth stamps close to, not equal to, the RGB stamps
    rgb_lines, depth_lines = ["# color images", "# file: 'fixture'", "# timestamp filename"], ["# depth maps"]
    images, depths = [], []
    for i in range(n):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        d = (rng.uniform(0.5, 4.0, (h, w)) * 5000).astype(np.uint16)
        cv2.imwrite(str(root / "rgb" / f"{t_rgb[i]:.6f}.png"), img)
        cv2.imwrite(str(root / "depth" / f"{t_depth[i]:.6f}.png"), d)
        rgb_lines.append(f"{t_rgb[i]:.6f} rgb/{t_rgb[i]:.6f}.png")
        depth_lines.append(f"{t_depth[i]:.6f} depth/{t_depth[i]:.6f}.png")
        images.append(img)
        depths.append(d.astype(np.float32) / 5000)
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    # ground truth at 100 Hz, straight line at 1 m/s along x, fixed rotation
    t_gt = np.arange(t_rgb[0] - 0.1, t_rgb[-1] + 0.1, 0.01)
    T = np.tile(np.eye(4), (len(t_gt), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    T[:, 0, 3] = t_gt - t_rgb[0]
    write_tum(root / "groundtruth.txt", t_gt, T)
    if eth3d:
        (root / "calibration.txt").write_text("60.5 61.0 31.5 23.5\n")
    return t_rgb, images, depths


@pytest.mark.parametrize("fmt", ["tum", "eth3d"])
def test_tum_and_eth3d_fixtures(tmp_path, fmt):
    root = tmp_path / ("rgbd_dataset_freiburg1_xyz" if fmt == "tum" else "eth3d_table_3")
    t_rgb, images, depths = _write_tum_like(root, eth3d=fmt == "eth3d")
    assert detect_format(root) == fmt
    src = open_input(root, crop_multiple=1)
    assert src.name == fmt and len(src) == len(images) and src.has_depth
    if fmt == "tum":  # TUM's published freiburg1 calibration, from the folder name
        assert np.allclose(src.native_intrinsics, [517.3, 516.5, 318.6, 255.3]) and src.distortion.size == 5
        src = open_input(root, crop_multiple=1, intrinsics=[60.5, 61.0, 31.5, 23.5])
    else:
        assert np.allclose(src.native_intrinsics, [60.5, 61.0, 31.5, 23.5]) and src.distortion.size == 0
    ts, T = src.ground_truth()
    assert np.allclose(ts, t_rgb)
    assert np.allclose(T[:, 0, 3], t_rgb - t_rgb[0], atol=1e-6)  # interpolated at the RGB stamps
    for f in src:
        assert np.array_equal(f.image, images[f.index])
        assert np.allclose(f.depth, depths[f.index])


def test_tum_missing_image_is_reported(tmp_path):
    root = tmp_path / "seq"
    _write_tum_like(root)
    next((root / "rgb").iterdir()).unlink()
    with pytest.raises(InputError, match="images listed in .*rgb.txt are missing"):
        open_input(root)


def test_euroc_groundtruth_csv_equals_tum(shared_data, tmp_path):
    """The same body-frame ground truth given as EuRoC csv (ns) gives the same camera poses."""
    from stvo.data.trajectory_io import read_tum, write_euroc_csv

    path = shared_data / "euroc" / "V1_01_easy_micro"
    ts, T = read_tum(path / "groundtruth_tum.txt")
    write_euroc_csv(tmp_path / "data.csv", ts, T)
    a = open_input(path).ground_truth()
    b = open_input(path, groundtruth=tmp_path / "data.csv").ground_truth()
    assert np.allclose(a[0], b[0]) and np.abs(a[1] - b[1]).max() < 1e-6
