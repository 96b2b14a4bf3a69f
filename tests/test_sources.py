"""Log readers (TartanDrive 2.0 processed, KITTI odometry, plain folder) and the source registry.

Round trips: a synthetic run is written out in each format's native conventions (points in each
sensor's own frame, which is not the vehicle frame) by the independent writers in ``_formats``,
read back through the registry (format guessed from the path), and its maps must reproduce the maps
of the original run. These formats carry no per-point time, so the original run is compared with
its per-point times dropped.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from _formats import (
    IMAGE_H,
    IMAGE_W,
    lidar_camera_run,
    shifted_run,
    without_point_times,
    write_folder,
    write_kitti,
    write_pcd,
    write_ply,
    write_tartandrive,
)
from _synthetic import SMALL_GRID, T_VEH_LIDAR, T_VEH_STEREO, make_run
from dbff.dataset.store import DatasetStore, StoreConfig
from dbff.errors import InputError
from dbff.fusion.generate import generate
from dbff.fusion.mapping import LocalMapper, MapperConfig
from dbff.fusion.pairs import PairBuilder
from dbff.fusion.plan import plan_samples
from dbff.sections import FusionConfig
from dbff.sources import get_source, guess_source, open_run, sources
from dbff.sources._common import Extrinsic, decode_packed_rgb
from dbff.sources.folder import read_cloud
from dbff.sources.kitti import colour_points
from dbff.sources.tartandrive import CAMERA_T_CAMERA_VEHICLE, TartanDriveConfig

torch.set_num_threads(2)

# Sampled on the stereo stamps, which every format keeps (TartanDrive's odometry is denser than the
# original poses, so pose-clock indices would differ).
FUSION = FusionConfig(sample_every_frames=8, past_s=1.0, future_m=2.0, future_s_max=5.0, clock="stereo")
TD_FOLDERS = {"stereo": "stereo_colored_point_cloud", "lidar": "velodyne_0"}


def _extrinsic(T: np.ndarray) -> Extrinsic:
    return Extrinsic(tuple(T[:3, 3]), tuple(Rotation.from_matrix(T[:3, :3]).as_quat()))


@pytest.fixture(scope="module")
def synth():
    """The original run (no per-point time) and its maps."""
    run = without_point_times(make_run(duration_s=4.0, n_stereo=600, n_lidar=600, with_truth=False))
    return run, _maps(run)


def _maps(run):
    plan = plan_samples(run, FUSION, SMALL_GRID)
    builder = PairBuilder(run, LocalMapper(SMALL_GRID, MapperConfig()), FUSION)
    return plan, [builder.build(p) for p in plan], len(builder.cache.skipped)


def _layers(m):
    return {k: getattr(m, k).numpy() for k in ("rgb_u8", "height_m", "mask_stereo", "mask_lidar")}


def assert_same_maps(expected, got, *, mask_frac: float = 0.0, height_atol: float = 1e-5, rgb_frac: float = 0.0):
    """Same plan and maps. Masks and heights (beyond ``height_atol`` m) may differ in ``mask_frac``
    of the observed cells, rgb in ``rgb_frac`` of the common cells: float32 re-expression can move a
    point across a cell edge (changing two cells' masks or IDW heights) or change which of two
    equidistant points is closest."""
    plan_a, maps_a, _ = expected
    plan_b, maps_b, _ = got
    assert [p.index for p in plan_a] == [p.index for p in plan_b]
    np.testing.assert_allclose([(p.t, p.t_end) for p in plan_a], [(p.t, p.t_end) for p in plan_b], atol=1e-6)
    assert len(plan_a) >= 2
    for a, b in zip(maps_a, maps_b):
        for which in ("input", "label"):
            la, lb = _layers(getattr(a, which)), _layers(getattr(b, which))
            for mask in ("mask_stereo", "mask_lidar"):
                assert la[mask].sum() > 500, "the test needs well-observed maps"
                assert (la[mask] != lb[mask]).sum() <= mask_frac * la[mask].sum(), (which, mask)
            both = la["mask_lidar"] & lb["mask_lidar"]
            off = np.abs(la["height_m"][both] - lb["height_m"][both]) > height_atol
            assert off.sum() <= mask_frac * both.sum(), (which, "height", np.abs(la["height_m"] - lb["height_m"])[both].max())
            both = la["mask_stereo"] & lb["mask_stereo"]
            diff = (la["rgb_u8"][:, both] != lb["rgb_u8"][:, both]).any(0).sum()
            assert diff <= rgb_frac * both.sum(), (which, "rgb")


# -------------------------------------------------------------------------------- TartanDrive



def assert_same_generation(run, got, tmp_path, fusion) -> None:
    """``fusion.generate`` of the original and the read-back run give the same stores: identical
    masks and colours, heights within float32 rounding (format-1 stores: float32 heights, masks
    stored)."""
    stores = {}
    for name, r in (("orig", run), ("read", got)):
        generate(r, tmp_path / f"{name}.zarr", SMALL_GRID, MapperConfig(), fusion, StoreConfig(format=1), progress=False)
        stores[name] = DatasetStore.open(tmp_path / f"{name}.zarr")
    for layer in ("input/rgb", "input/mask_stereo", "input/mask_lidar", "label/rgb", "label/mask_lidar"):
        np.testing.assert_array_equal(stores["orig"].array(layer)[:], stores["read"].array(layer)[:], err_msg=layer)
    np.testing.assert_allclose(stores["orig"].array("label/height")[:], stores["read"].array("label/height")[:], atol=1e-5)

def test_tartandrive_round_trip_drops_repeated_frames(tmp_path, synth):
    run, expected = synth
    write_tartandrive(run, tmp_path / "run", TD_FOLDERS, repeat_after=(3, 11))
    cfg = TartanDriveConfig(stereo=_extrinsic(T_VEH_STEREO), velodyne_0=_extrinsic(T_VEH_LIDAR))
    assert guess_source(tmp_path / "run").name == "tartandrive"
    got = open_run(tmp_path / "run", config=cfg)
    assert [s.name for s in got.streams] == ["stereo", "velodyne_0"]
    assert got.meta["dropped_repeated_frames"] == {"stereo": 2, "velodyne_0": 2}
    np.testing.assert_array_equal(got.streams[0].times, run.streams[0].times)
    assert got.imu.values.shape[1] == 6 and got.shock.columns == ("FL", "FR", "RL", "RR")
    # Float32 points are stored exactly and the 100 Hz odometry keeps the 10 Hz knots, so the maps
    # agree to rounding.
    assert_same_maps(expected, _maps(got))
    # The same through fusion.generate and the store: identical masks and colours.
    assert_same_generation(run, got, tmp_path, FUSION)


def test_tartandrive_default_extrinsics_and_a_missing_one_fails(tmp_path, synth):
    # Stereo points written in TartanDrive's camera optical frame (its published T_camera_vehicle):
    # the default must read them back. (The LiDAR keeps its own frame, given as an option: its
    # identity default also moves the sensor origin, hence the IDW range weights.)
    run, expected = synth
    T_cam = CAMERA_T_CAMERA_VEHICLE.T_vehicle_sensor()
    write_tartandrive(run, tmp_path / "run", TD_FOLDERS, frames={"stereo": T_cam})
    # The camera looks forward (optical z ~ vehicle +x) and is pitched down.
    assert T_cam[:3, 2] @ [1, 0, 0] > 0.95 and T_cam[:3, 2] @ [0, 0, 1] < -0.1
    # Re-expressing points in another frame rounds them to float32 (~1e-6 m at 10 m).
    lidar = {"xyz_m": list(T_VEH_LIDAR[:3, 3]), "quat_xyzw": list(Rotation.from_matrix(T_VEH_LIDAR[:3, :3]).as_quat())}
    got = open_run(tmp_path / "run", velodyne_0=lidar)
    assert_same_maps(expected, _maps(got), mask_frac=2e-3, height_atol=1e-4, rgb_frac=5e-3)
    wrong = open_run(tmp_path / "run", velodyne_0=lidar, stereo={"inverse": False, "xyz_m": [0.17265, -0.15227, 0.05708],
                                             "quat_xyzw": [0.55940, -0.54718, 0.44603, 0.43442]})
    with pytest.raises(AssertionError):
        assert_same_maps(expected, _maps(wrong), mask_frac=2e-3, height_atol=1e-4, rgb_frac=5e-3)


def _tiny_td(root, n=4, cloud_cols=4):
    (root / "super_odom").mkdir(parents=True)
    t = np.arange(0, 1.0, 0.01)
    odom = np.zeros((len(t), 13))
    odom[:, 0] = t
    odom[:, 6] = 1.0
    np.save(root / "super_odom" / "odometry.npy", odom)
    (root / "super_odom" / "timestamps.txt").write_text("\n".join(repr(float(v)) for v in t))
    d = root / "stereo_colored_point_cloud"
    d.mkdir()
    for i in range(n):
        np.save(d / f"{i:06d}.npy", np.full((5, cloud_cols), float(i), np.float32))
    (d / "timestamps.txt").write_text("\n".join(str(0.1 + 0.1 * i) for i in range(n)))
    return d


def test_tartandrive_errors_name_the_folder_file_and_row(tmp_path):
    d = _tiny_td(tmp_path / "a")
    run = open_run(tmp_path / "a")
    assert run.meta["duplicate_poses"] == 0 and run.imu is None
    odom_t = tmp_path / "a" / "super_odom" / "timestamps.txt"
    t = np.arange(0, 1.0, 0.01)
    t[5] = t[4]  # a repeated odometry row
    odom_t.write_text("\n".join(repr(float(v)) for v in t))
    assert open_run(tmp_path / "a").meta["duplicate_poses"] == 1
    t[5] = t[3]
    odom_t.write_text("\n".join(repr(float(v)) for v in t))
    with pytest.raises(InputError, match=r"super_odom/timestamps.txt: timestamp 5 \(0.03 s\) goes backwards"):
        open_run(tmp_path / "a")
    odom_t.write_text("\n".join(repr(float(v)) for v in np.arange(0, 1.0, 0.01)))
    with pytest.raises(InputError, match="run 'a' has no 'imu'"):
        run.require("imu")
    (d / "timestamps.txt").write_text("0.1\n0.3\n0.2\n0.4\n")
    with pytest.raises(InputError, match=r"stereo_colored_point_cloud/timestamps.txt: timestamp 2 .* goes backwards"):
        open_run(tmp_path / "a")
    (d / "timestamps.txt").write_text("0.1\n0.2\n0.2\n0.4\n")  # equal stamp: a filled frame
    run = open_run(tmp_path / "a")
    assert run.meta["dropped_repeated_frames"] == {"stereo": 1} and len(run.streams[0]) == 3
    (d / "timestamps.txt").write_text("0.1\n0.2\n0.3\n")
    with pytest.raises(InputError, match="3 timestamps for 4 .npy files"):
        open_run(tmp_path / "a")

    d = _tiny_td(tmp_path / "b", cloud_cols=3)
    with pytest.raises(InputError, match=r"000000.npy: expected an array of shape \(N, 4\), got \(5, 3\)"):
        open_run(tmp_path / "b").streams[0].frame(0)
    np.save(tmp_path / "b" / "super_odom" / "odometry.npy", np.zeros((100, 7)))
    with pytest.raises(InputError, match=r"odometry.npy: expected an array of shape \(N, 13\)"):
        open_run(tmp_path / "b", source="tartandrive")

    _tiny_td(tmp_path / "c")
    import shutil

    shutil.rmtree(tmp_path / "c" / "super_odom")
    with pytest.raises(InputError, match="super_odom: missing odometry folder"):
        open_run(tmp_path / "c", source="tartandrive")
    _tiny_td(tmp_path / "e")
    shutil.rmtree(tmp_path / "e" / "stereo_colored_point_cloud")
    with pytest.raises(InputError, match="no point-cloud folder"):
        open_run(tmp_path / "e", source="tartandrive")


def test_preset_holds_the_defaults():
    from dbff.config import from_dict, load_yaml

    assert from_dict(TartanDriveConfig, load_yaml("tartandrive")["tartandrive"], "tartandrive") == TartanDriveConfig()


def test_packed_rgb_decodes_pcl_bits():
    bits = np.array([0x00FF8001, 0x00000000, 0x00123456], dtype=np.uint32)
    assert decode_packed_rgb(bits.view(np.float32)).tolist() == [[255, 128, 1], [0, 0, 0], [0x12, 0x34, 0x56]]


def test_nan_and_empty_clouds_pass_through_and_are_counted(tmp_path):
    d = _tiny_td(tmp_path / "a")
    np.save(d / "000001.npy", np.zeros((0, 4), np.float32))
    cloud = np.zeros((4, 4), np.float32)
    cloud[:, 0] = [1.0, np.nan, np.inf, 2.0]
    np.save(d / "000002.npy", cloud)
    run = open_run(tmp_path / "a")
    assert len(run.streams[0].frame(1)) == 0
    cfg = FusionConfig(sample_every_frames=50, past_s=0.3, future_m=0.1, future_s_max=0.5)
    builder = PairBuilder(run, LocalMapper(SMALL_GRID, MapperConfig(height_source="stereo")), cfg)
    plan = plan_samples(run, cfg, SMALL_GRID)
    maps = builder.build(plan[0])
    assert maps.label.stats["n_nonfinite"] == 2


# -------------------------------------------------------------------------------------- KITTI


def test_kitti_round_trip_coloured_lidar(tmp_path):
    run = lidar_camera_run()
    reference = write_kitti(run, tmp_path / "dataset")
    seq = tmp_path / "dataset" / "sequences" / "00"
    assert guess_source(seq).name == "kitti"
    got = open_run(seq)
    assert [(s.name, s.kind) for s in got.streams] == [("velodyne_rgb", "stereo"), ("velodyne", "lidar")]
    # The depth test has work to do: some points in the image are hidden behind nearer ones.
    f_ref, f_got = reference.streams[0].frame(5), got.streams[0].frame(5)
    assert 100 < len(f_ref) < 0.9 * len(run.streams[0].frame(5))
    np.testing.assert_array_equal(f_got.xyz, f_ref.xyz)
    np.testing.assert_array_equal(f_got.rgb_u8, f_ref.rgb_u8)
    np.testing.assert_allclose(got.poses.xyz, run.poses.xyz, atol=1e-9)
    assert_same_maps(_maps(reference), _maps(got), height_atol=1e-5)
    with pytest.raises(InputError, match="has no 'imu'"):
        got.require("imu")
    with pytest.raises(InputError, match="a KITTI dataset root; open one sequence folder"):
        open_run(tmp_path / "dataset", source="kitti")


def test_kitti_projection_hand_computed():
    # P: f = 100 px, c = (50, 20); Tr: the pure axis swap. Velodyne (5, 0.5, -0.3) -> cam0
    # (-0.5, 0.3, 5) -> u = 100 * -0.5 / 5 + 50 = 40, v = 100 * 0.3 / 5 + 20 = 26. A point twice as
    # far along the same ray is hidden; one 5 cm farther is within the 0.1 m depth tolerance; one
    # behind the camera is not coloured.
    P = np.array([[100.0, 0, 50, 0], [0, 100, 20, 0], [0, 0, 1, 0]])
    Tr = np.eye(4)
    Tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    image = np.zeros((40, 100, 3), np.uint8)
    image[26, 40] = [200, 10, 30]
    xyz = np.array([[10.0, 1.0, -0.6], [5.0, 0.5, -0.3], [5.05, 0.505, -0.303], [-5.0, 0.5, -0.3]], np.float32)
    idx, rgb = colour_points(xyz, image, P, Tr, depth_tolerance_m=0.1, min_depth_m=0.1)
    assert idx.tolist() == [1, 2]
    assert rgb.tolist() == [[200, 10, 30], [200, 10, 30]]


def test_kitti_world_is_z_up_and_errors(tmp_path):
    from PIL import Image

    seq = tmp_path / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "image_2").mkdir()
    for i in range(3):
        np.zeros((2, 4), np.float32).tofile(seq / "velodyne" / f"{i:06d}.bin")
        Image.fromarray(np.zeros((IMAGE_H, IMAGE_W, 3), np.uint8)).save(seq / "image_2" / f"{i:06d}.png")
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    Tr = np.eye(4)
    Tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    (seq / "calib.txt").write_text("P2: " + " ".join(["1"] * 12) + "\nTr: " + " ".join(map(str, Tr[:3].reshape(-1))) + "\n")
    # Native KITTI poses: identity first, then 1 m forward along cam0 z per frame.
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "07.txt").write_text("".join(f"1 0 0 0 0 1 0 0 0 0 1 {i}\n" for i in range(3)))
    run = open_run(seq)
    np.testing.assert_allclose(run.poses.xyz, [[0, 0, 0], [1, 0, 0], [2, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(run.poses.quat_xyzw[0], [0, 0, 0, 1], atol=1e-12)
    (seq / "calib.txt").write_text("P2: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(InputError, match=r"calib.txt: no 'Tr' entry"):
        open_run(seq)
    (seq / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\nTr: " + " ".join(map(str, Tr[:3].reshape(-1))) + "\n")
    with pytest.raises(InputError, match=r"no 'P2' entry"):
        open_run(seq)
    assert len(open_run(seq, camera="").streams) == 1
    (seq / "times.txt").write_text("0.0\n0.1\n0.1\n")
    with pytest.raises(InputError, match=r"times.txt: timestamp 2 \(0.1 s\) repeats"):
        open_run(seq, camera="")
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    (seq / "velodyne" / "000001.bin").write_bytes(b"\0" * 20)
    with pytest.raises(InputError, match=r"000001.bin: 20 bytes is not a whole number"):
        open_run(seq, camera="").streams[0].frame(1)


# ------------------------------------------------------------------------------- plain folder


@pytest.mark.parametrize(
    "fmt,naming,poses",
    [
        ("npy", "timestamps", "poses.txt"),
        ("ply_ascii", "seconds", "poses.csv"),
        ("ply_binary", "timestamps", "poses.txt"),
        ("ply_binary_big", "timestamps", "poses.txt"),
        ("pcd_ascii", "timestamps", "poses.csv"),
        ("pcd_binary", "nanos", "poses.txt"),
    ],
)
def test_folder_round_trip(tmp_path, synth, fmt, naming, poses):
    run, expected = synth
    if naming == "nanos":  # epoch-like stamps so names have >= 16 digits
        run = shifted_run(run, 1.6e9)
        expected = _maps(run)
    write_folder(run, tmp_path / "run", fmt, naming, poses)
    assert guess_source(tmp_path / "run").name == "folder"
    got = open_run(tmp_path / "run")
    assert [(s.name, s.kind) for s in got.streams] == [("lidar", "lidar"), ("stereo", "stereo")]
    np.testing.assert_allclose(got.streams[1].T_vehicle_sensor, T_VEH_STEREO, atol=1e-12)
    # Streams come back in folder-name order; the maps do not depend on it (RGB comes from the
    # stereo stream alone, height from the LiDAR alone).
    if naming == "nanos":
        # Whole nanoseconds at 1.6e9 s round the stamps by up to ~2e-7 s (float64 spacing there),
        # i.e. ~0.5 um of travel: a point may cross a cell edge.
        assert_same_maps(expected, _maps(got), mask_frac=1e-3, height_atol=1e-4, rgb_frac=1e-3)
    else:
        assert_same_maps(expected, _maps(got), height_atol=1e-5)


@pytest.mark.parametrize("fmt", ["pcd_binary", "ply_ascii"])
def test_folder_round_trip_with_per_point_time(tmp_path, fmt):
    # The original LiDAR sweeps carry per-point offsets dt_s; a "time" field keeps them.
    run = make_run(duration_s=4.0, n_stereo=600, n_lidar=600, with_truth=False)
    write_folder(run, tmp_path / "run", fmt, point_time=True)
    got = open_run(tmp_path / "run")
    f = got.streams[0].frame(3)
    np.testing.assert_array_equal(f.dt_s, run.streams[1].frame(3).dt_s)
    assert_same_maps(_maps(run), _maps(got), height_atol=1e-5)


def test_cloud_files_agree_across_formats(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    paths = []
    for kind in ("ascii", "binary_little_endian", "binary_big_endian"):
        write_ply(tmp_path / f"{kind}.ply", xyz, rgb, kind)
        paths.append(tmp_path / f"{kind}.ply")
    for kind in ("ascii", "binary"):
        write_pcd(tmp_path / f"{kind}.pcd", xyz, rgb, kind)
        paths.append(tmp_path / f"{kind}.pcd")
    for p in paths:
        got_xyz, got_rgb, _ = read_cloud(p)
        np.testing.assert_array_equal(got_xyz, xyz, err_msg=p.name)
        np.testing.assert_array_equal(got_rgb, rgb, err_msg=p.name)
    write_pcd(tmp_path / "plain.pcd", xyz, None, "binary")
    assert read_cloud(tmp_path / "plain.pcd")[1] is None
    write_pcd(tmp_path / "empty.pcd", xyz[:0], None, "ascii")
    assert read_cloud(tmp_path / "empty.pcd")[0].shape == (0, 3)
    data = (tmp_path / "binary.pcd").read_bytes()
    (tmp_path / "cut.pcd").write_bytes(data[:-7])
    with pytest.raises(InputError, match="cut.pcd: truncated"):
        read_cloud(tmp_path / "cut.pcd")
    (tmp_path / "lzf.pcd").write_bytes(data.replace(b"DATA binary", b"DATA binary_compressed"))
    with pytest.raises(InputError, match="binary_compressed' is not supported"):
        read_cloud(tmp_path / "lzf.pcd")
    data = (tmp_path / "binary_little_endian.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-5])
    with pytest.raises(InputError, match="cut.ply: truncated"):
        read_cloud(tmp_path / "cut.ply")
    # A LiDAR PCD as drivers write it: extra fields of mixed sizes, a COUNT > 1 field, padding.
    rec = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                             ("_", "u1", (2,)), ("time", "<f8")])
    rec["x"], rec["y"], rec["z"], rec["ring"], rec["time"] = [1, 2, 3, 4], 5, [6, 7, 8, np.nan], 3, 0.25
    head = ("VERSION 0.7\nFIELDS x y z intensity ring _ time\nSIZE 4 4 4 4 2 1 8\nTYPE F F F F U U F\n"
            "COUNT 1 1 1 1 1 2 1\nWIDTH 4\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA binary\n")
    (tmp_path / "velo.pcd").write_bytes(head.encode() + rec.tobytes())
    got_xyz, got_rgb, dt = read_cloud(tmp_path / "velo.pcd", time_field="time", time_scale_s=2.0)
    assert got_rgb is None and dt.tolist() == [0.5] * 4
    np.testing.assert_array_equal(got_xyz, np.stack([rec["x"], rec["y"], rec["z"]], 1))
    ascii_rows = "\n".join(f"{r['x']} {r['y']} {r['z']} 0 3 0 0 0.25" for r in rec)
    (tmp_path / "velo_ascii.pcd").write_text(head.replace("DATA binary", "DATA ascii") + ascii_rows + "\n")
    np.testing.assert_array_equal(read_cloud(tmp_path / "velo_ascii.pcd")[0], got_xyz)
    np.save(tmp_path / "bad.npy", np.zeros((3, 5)))
    with pytest.raises(InputError, match=r"bad.npy: expected a \(P, 3\), \(P, 4\) or \(P, 6\) array"):
        read_cloud(tmp_path / "bad.npy")


def _tiny_folder(root, stamps=(0.1, 0.2, 0.3), poses_t=(0.0, 0.5, 1.0)):
    (root / "clouds").mkdir(parents=True)
    for i, _ in enumerate(stamps):
        np.save(root / "clouds" / f"{i:06d}.npy", np.ones((3, 3), np.float32))
    (root / "clouds" / "timestamps.txt").write_text("\n".join(map(str, stamps)) + "\n")
    (root / "poses.txt").write_text("".join(f"{t} {t} 0 0 0 0 0 1\n" for t in poses_t))


def test_folder_errors_and_pose_gaps(tmp_path):
    _tiny_folder(tmp_path / "a", stamps=(0.1, 0.3, 0.2))
    with pytest.raises(InputError, match=r"clouds/timestamps.txt: timestamp 2 \(0.2 s\) goes backwards"):
        open_run(tmp_path / "a")
    _tiny_folder(tmp_path / "b", poses_t=(0.0, 0.5, 0.5))
    with pytest.raises(InputError, match=r"poses.txt: timestamps must be strictly increasing; t\[1\]"):
        open_run(tmp_path / "b")
    # Poses 0.0 and 1.0 only: the 1 s gap exceeds max_gap_s = 0.5, the three frames inside it are
    # counted (and fusion skips them); a larger max_gap_s bridges it.
    _tiny_folder(tmp_path / "c", poses_t=(0.0, 1.0))
    run = open_run(tmp_path / "c")
    assert run.meta["frames_outside_poses"] == {"clouds": 3} and run.streams[0].kind == "lidar"
    assert open_run(tmp_path / "c", max_gap_s=1.5).meta["frames_outside_poses"] == {"clouds": 0}
    (tmp_path / "c" / "clouds" / "timestamps.txt").unlink()
    with pytest.raises(InputError, match=r"000000.npy: cannot read a timestamp from the file name"):
        open_run(tmp_path / "c")
    (tmp_path / "d" / "clouds").mkdir(parents=True)
    with pytest.raises(InputError, match="missing poses.txt"):
        open_run(tmp_path / "d", source="folder")
    # A flat clouds/ folder whose clouds carry colours is a stereo stream.
    _tiny_folder(tmp_path / "f")
    for i in range(3):
        np.save(tmp_path / "f" / "clouds" / f"{i:06d}.npy", np.ones((3, 6), np.float32))
    assert open_run(tmp_path / "f").streams[0].kind == "stereo"
    assert open_run(tmp_path / "f", kinds={"clouds": "lidar"}).streams[0].kind == "lidar"
    _tiny_folder(tmp_path / "e")
    with pytest.raises(InputError, match="config names stream 'lidar', which has no folder"):
        open_run(tmp_path / "e", kinds={"lidar": "stereo"})
    (tmp_path / "e" / "folder.yaml").write_text("extrinsics:\n  clouds:\n    xyz_m: [1, 2]\n")
    with pytest.raises(InputError, match="folder.extrinsics.clouds.xyz_m"):
        open_run(tmp_path / "e")


def _pose_rows(n: int = 6, yaw_step: float = 0.1) -> np.ndarray:
    """``t x y z qx qy qz qw`` of a vehicle driving level along a gentle curve."""
    t = np.arange(n) * 0.1
    q = Rotation.from_euler("z", yaw_step * np.arange(n)[:, None]).as_quat()
    return np.column_stack([t, t * 2.0, t * 0.1, np.zeros(n), q])


def test_poses_with_semicolons_named_columns_and_bad_quaternions(tmp_path):
    from dbff.sources.folder import read_poses_file

    rows = _pose_rows()
    want = read_poses_file(_write(tmp_path / "ref.txt", rows, " "), 0.5)
    got = read_poses_file(_write(tmp_path / "semi.csv", rows, ";"), 0.5)  # European CSV
    np.testing.assert_allclose(got.to_array(), want.to_array())
    # A header naming the columns in w x y z order is read in that order.
    wxyz = rows[:, [0, 1, 2, 3, 7, 4, 5, 6]]
    got = read_poses_file(_write(tmp_path / "wxyz.csv", wxyz, ",", header="time,x,y,z,qw,qx,qy,qz"), 0.5)
    np.testing.assert_allclose(got.to_array(), want.to_array())
    # Without the header, w x y z read as x y z w puts the vehicle upside down: refused.
    with pytest.raises(InputError, match=r"wxyz_bare.csv: the vehicle is upside down.*w x y z order"):
        read_poses_file(_write(tmp_path / "wxyz_bare.csv", wxyz, ","), 0.5)
    bad = rows.copy()
    bad[3, 4:] *= 2.0
    with pytest.raises(InputError, match=r"norm.csv:4: quaternion has norm 2, expected 1"):
        read_poses_file(_write(tmp_path / "norm.csv", bad, ","), 0.5)


def _write(path, rows: np.ndarray, sep: str, header: str | None = None):
    text = (header + "\n" if header else "") + "".join(sep.join(repr(float(v)) for v in r) + "\n" for r in rows)
    path.write_text(text)
    return path


def test_kitti_poses_that_are_not_rotations_are_refused(tmp_path):
    from dbff.sources.kitti import read_poses

    good = "".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(3))
    (tmp_path / "ok.txt").write_text(good)
    assert read_poses(tmp_path / "ok.txt").shape == (3, 4, 4)
    (tmp_path / "scaled.txt").write_text(good + "2 0 0 3 0 2 0 0 0 0 2 0\n")
    with pytest.raises(InputError, match=r"scaled.txt:4: the 3x3 part of the pose is not a rotation"):
        read_poses(tmp_path / "scaled.txt")
    (tmp_path / "mirror.txt").write_text("1 0 0 0 0 1 0 0 0 0 -1 0\n")
    with pytest.raises(InputError, match=r"mirror.txt:1: .*not a rotation.*det -1"):
        read_poses(tmp_path / "mirror.txt")


# ------------------------------------------------------------------------------------ registry


def test_guesses_are_specific(tmp_path, synth):
    run, _ = synth
    write_tartandrive(run, tmp_path / "td", TD_FOLDERS)
    write_folder(run, tmp_path / "folder", "npy")
    write_kitti(lidar_camera_run(duration_s=0.5, n=20), tmp_path / "kitti")
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "run.json").write_text(json.dumps({"format": "dbff-sim"}))
    paths = {"tartandrive": tmp_path / "td", "folder": tmp_path / "folder",
             "kitti": tmp_path / "kitti" / "sequences" / "00", "sim": tmp_path / "sim"}
    for name, path in paths.items():
        accepted = [s for s, src in sources().items() if src.guess(path)]
        assert accepted == [name], (name, accepted)
    assert not any(src.guess(tmp_path) for src in sources().values())
    with pytest.raises(InputError, match="known sources: folder, kitti, rosbag, sim, tartandrive"):
        get_source("nope")
    with pytest.raises(InputError, match="cannot tell which format"):
        guess_source(tmp_path)


@pytest.mark.slow
def test_cli_generate_guesses_the_format(tmp_path, synth):
    import subprocess
    import sys

    run, _ = synth
    write_folder(run, tmp_path / "run", "pcd_binary")
    grid = ["grid.length_m=8", "grid.width_m=8", "grid.res_m=0.04", "grid.proximal_m=2", "fusion.past_s=1",
            "fusion.future_m=2", "fusion.future_s_max=5", "fusion.sample_every_frames=8", "fusion.clock=stereo"]
    args = [sys.executable, "-m", "dbff", "generate", str(tmp_path / "run"), "--out", str(tmp_path / "s.zarr")]
    res = subprocess.run(args + [a for g in grid for a in ("--set", g)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert DatasetStore.open(tmp_path / "s.zarr").array("input/count_lidar").shape[0] == 2


@pytest.mark.parametrize("version", [(1, 0), (2, 0)])
def test_npy_rows_equal_np_load_and_errors_name_the_file(tmp_path, version):
    from dbff.sources._common import NpyRows

    rng = np.random.default_rng(0)
    for name, arr, tail in (("xyz.npy", rng.normal(size=(50, 3)).astype(np.float32), (3,)),
                            ("rgb.npy", rng.integers(0, 255, (50, 3), dtype=np.uint8), (3,)),
                            ("dt.npy", rng.random(50), ())):
        path = tmp_path / name
        with open(path, "wb") as f:
            np.lib.format.write_array(f, arr, version=version)
        rows = NpyRows(path, tail)
        assert rows.shape == arr.shape and rows.dtype == arr.dtype and len(rows) == 50
        for a, b in ((0, 50), (7, 19), (49, 50), (10, 10)):
            got = rows[a:b]
            np.testing.assert_array_equal(got, arr[a:b])
            assert got.dtype == arr.dtype and got.flags.writeable
    np.save(tmp_path / "empty.npy", np.zeros((0,), np.float32))
    assert NpyRows(tmp_path / "empty.npy", (3,))[0:0].shape == (0, 3)
    np.save(tmp_path / "four.npy", np.zeros((5, 4), np.float32))
    with pytest.raises(InputError, match=r"four\.npy: expected an array of shape \(N, 3\)"):
        NpyRows(tmp_path / "four.npy", (3,))
    data = (tmp_path / "xyz.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[:-7])
    with pytest.raises(InputError, match=r"cut\.npy: truncated"):
        NpyRows(tmp_path / "cut.npy", (3,))
    np.save(tmp_path / "f.npy", np.asfortranarray(np.zeros((4, 3), np.float32)))
    with pytest.raises(InputError, match=r"f\.npy: .*Fortran"):
        NpyRows(tmp_path / "f.npy", (3,))
    (tmp_path / "junk.npy").write_bytes(b"not an array")
    with pytest.raises(InputError, match=r"junk\.npy: not a readable"):
        NpyRows(tmp_path / "junk.npy", (3,))
    with pytest.raises(InputError, match=r"gone\.npy: missing"):
        NpyRows(tmp_path / "gone.npy", (3,))
