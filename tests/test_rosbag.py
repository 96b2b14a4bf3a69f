"""ROS log reader: round trips through ROS1 (split into several bags), ROS2 sqlite3 and mcap logs
written with rosbags' own writers; PointCloud2 decoding against hand-built buffers; robustness."""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rosbags")

from scipy.spatial.transform import Rotation  # noqa: E402

from _bags import CLOUD_TOPICS, bag_messages, messages, write_bag, write_messages  # noqa: E402
from _synthetic import SMALL_GRID, T_VEH_LIDAR, T_VEH_STEREO, make_run  # noqa: E402
from dbff.errors import InputError, MissingDependencyError  # noqa: E402
from dbff.fusion.mapping import LocalMapper, MapperConfig  # noqa: E402
from dbff.fusion.pairs import PairBuilder
from dbff.fusion.plan import plan_samples
from dbff.sections import FusionConfig
from dbff.sources import guess_source, open_run  # noqa: E402
from dbff.sources.pointcloud2 import decode_pointcloud2
from dbff.sources.rosbag import RosbagConfig
from test_sources import assert_same_generation, assert_same_maps  # noqa: E402

# As test_sources' FUSION, with a past window that does not end on a frame stamp: bag stamps are
# whole nanoseconds, so a frame exactly on the window's edge could fall either side of it.
FUSION = FusionConfig(sample_every_frames=8, past_s=0.95, future_m=2.0, future_s_max=5.0, clock="stereo")


def _maps(run):
    plan = plan_samples(run, FUSION, SMALL_GRID)
    builder = PairBuilder(run, LocalMapper(SMALL_GRID, MapperConfig()), FUSION)
    return plan, [builder.build(p) for p in plan], len(builder.cache.skipped)


@pytest.fixture(scope="module")
def synth():
    """The original run (LiDAR with per-point time) and its maps."""
    run = make_run(duration_s=4.0, n_stereo=600, n_lidar=600, with_truth=False)
    return run, _maps(run)


def _renamed(run):
    """The bag reader's stream names: the synthetic LiDAR is recorded on velodyne_0's topic."""
    return {"stereo": run.streams[0], "velodyne_0": run.streams[1]}


@pytest.mark.parametrize("kind,split", [("ros1", 3), ("sqlite3", 1), ("mcap", 1)])
def test_round_trip(tmp_path, synth, kind, split):
    run, expected = synth
    path = write_bag(run, tmp_path / "run", kind, split=split)
    assert guess_source(path).name == "rosbag"
    got = open_run(path)
    assert [(s.name, s.kind) for s in got.streams] == [("stereo", "stereo"), ("velodyne_0", "lidar")]
    assert got.meta["missing_topics"] == ["/velodyne_2/velodyne_points", "/livox/lidar"]
    # Sensor frames placed through /tf_static: stereo via the sensor head, the LiDAR by inverting
    # the transform whose parent it is.
    np.testing.assert_allclose(got.streams[0].T_vehicle_sensor, T_VEH_STEREO, atol=1e-12)
    np.testing.assert_allclose(got.streams[1].T_vehicle_sensor, T_VEH_LIDAR, atol=1e-12)
    for name, s in _renamed(run).items():
        g = next(x for x in got.streams if x.name == name)
        np.testing.assert_allclose(g.times, s.times, atol=1e-9)
        f, ref = g.frame(7), s.frame(7)
        np.testing.assert_array_equal(f.xyz, ref.xyz)
        if ref.rgb_u8 is not None:
            np.testing.assert_array_equal(f.rgb_u8, ref.rgb_u8)
        else:
            np.testing.assert_array_equal(f.dt_s, ref.dt_s)  # velodyne "time": float32 s
    # IMU rotated from its frame into the vehicle's; the racepak shock type from the log's own
    # definition (rosbags' stores do not have it).
    np.testing.assert_allclose(got.imu.values[0], [0, 0, 0.1, 0, 0, 9.81], atol=1e-12)
    assert got.shock.columns == ("FL", "FR", "RL", "RR")
    np.testing.assert_array_equal(got.shock.values[:2], [[1, 2, 3, 4], [2, 2, 3, 4]])
    assert got.wheel_speed is None  # no wheel radius given
    wheel = open_run(path, wheel_radius_m=0.5).wheel_speed.values[0]
    np.testing.assert_allclose(wheel, [np.pi, np.pi, 2 * np.pi, 0.0])  # 60 rpm at r = 0.5 m: pi m/s
    assert_same_maps(expected, _maps(got), height_atol=1e-5)


def test_generate_through_the_store_matches_the_original(tmp_path, synth):
    # Through fusion.generate and the store, from a split, lz4-compressed ROS1 run.
    run, _ = synth
    folder = write_bag(run, tmp_path / "run", "ros1", split=2, compression="lz4")
    assert b"compression=lz4" in (folder / "synth_0.bag").read_bytes()  # chunk headers say so
    got = open_run(folder)
    assert_same_generation(run, got, tmp_path, FUSION)


def _extrinsic(frame, T, inverse=False):
    if inverse:
        T = np.linalg.inv(T)
    return {"frame": frame, "xyz_m": list(T[:3, 3]), "quat_xyzw": list(Rotation.from_matrix(T[:3, :3]).as_quat()),
            "inverse": inverse}


def test_frames_without_tf_need_the_config_and_an_inverted_one_fails(tmp_path, synth):
    run, expected = synth
    path = write_bag(run, tmp_path / "run", "mcap", tf=False)
    with pytest.raises(InputError, match=r"topic /deep_cloud is in frame 'multisense/left_camera_optical_frame', "
                                         r"which /tf_static does not link to the vehicle frame 'base_link'"):
        open_run(path)
    cam, velo = CLOUD_TOPICS["stereo"][1], CLOUD_TOPICS["lidar"][1]
    # Config extrinsics in either direction (the LiDAR's given as T_sensor_vehicle).
    good = [_extrinsic(cam, T_VEH_STEREO), _extrinsic(velo, T_VEH_LIDAR, inverse=True)]
    got = open_run(path, extrinsics=good)
    assert got.imu is None  # its frame is not placed: left out, not an error
    assert_same_maps(expected, _maps(got), mask_frac=1e-3, height_atol=1e-4, rgb_frac=1e-3)
    wrong = [_extrinsic(cam, np.linalg.inv(T_VEH_STEREO)), good[1]]
    with pytest.raises(AssertionError):
        assert_same_maps(expected, _maps(open_run(path, extrinsics=wrong)), mask_frac=1e-3, height_atol=1e-4, rgb_frac=1e-3)


@pytest.mark.parametrize("kind,suffix", [("mcap", "mcap"), ("sqlite3", "db3")])
def test_bare_storage_file_and_pickled_loaders(tmp_path, monkeypatch, synth, kind, suffix):
    run, _ = synth
    folder = write_bag(run, tmp_path / "run", kind)
    (file,) = folder.glob(f"*.{suffix}")  # without its metadata.yaml: definitions from the file itself
    (folder / "metadata.yaml").unlink()
    assert guess_source(file).name == "rosbag"
    got = open_run(file)
    assert got.shock is not None
    stream = got.streams[1]
    copy = pickle.loads(pickle.dumps(stream))  # e.g. shipped to a worker: reopens the log there
    np.testing.assert_array_equal(copy.frame(5).xyz, stream.frame(5).xyz)
    assert copy.loader.log._reader is not stream.loader.log._reader
    # In a forked worker (another pid) the inherited reader, whose file offsets the parent shares,
    # is replaced by the worker's own.
    inherited = stream.loader.log._reader
    monkeypatch.setattr("os.getpid", lambda: -1)
    stream.frame(0)
    assert stream.loader.log._reader is not inherited


# ----------------------------------------------------------------------------- PointCloud2


def _field(name, offset, datatype, count=1):
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=count)


def _header(sec, nanosec):
    return SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id="livox_frame")


def test_pointcloud2_big_endian_padded_rows_and_livox_time():
    # 2 x 2 organised cloud, big-endian, float64 xyz, a count-3 field, Livox offset_time (uint32 ns)
    # and 5 bytes of padding at each row end. Built byte by byte with struct, not numpy.
    import struct

    pts = [((1.0, 2.0, 3.0), 1000), ((np.nan, 0.0, 0.0), 2000), ((-1.5, 0.25, 8.0), 3_000_000), ((4.0, 5.0, 6.0), 0)]
    step = 8 * 3 + 2 * 3 + 4 + 2  # xyz f8, normal-ish u2[3], offset_time u4, 2 pad bytes
    rows = []
    for r in range(2):
        row = b""
        for (x, y, z), ns in pts[2 * r: 2 * r + 2]:
            row += struct.pack(">ddd3HI2x", x, y, z, 7, 8, 9, ns)
        rows.append(row + b"\xee" * 5)
    msg = SimpleNamespace(
        header=_header(100, 500_000_000), height=2, width=2, is_bigendian=True, point_step=step, row_step=2 * step + 5,
        fields=[_field("x", 0, 8), _field("y", 8, 8), _field("z", 16, 8), _field("n", 24, 4, 3), _field("offset_time", 30, 6)],
        data=np.frombuffer(b"".join(rows), np.uint8))
    f = decode_pointcloud2(msg)
    assert f.t == 100.5 and f.rgb_u8 is None and f.xyz.dtype == np.float32
    np.testing.assert_array_equal(f.xyz, np.array([p for p, _ in pts], np.float32))  # NaN kept in place
    np.testing.assert_allclose(f.dt_s, [1e-6, 2e-6, 3e-3, 0.0], rtol=1e-6)
    assert decode_pointcloud2(msg, point_time=False).dt_s is None
    empty = SimpleNamespace(**{**vars(msg), "height": 1, "width": 0, "row_step": 0, "data": np.zeros(0, np.uint8)})
    assert len(decode_pointcloud2(empty)) == 0
    short = SimpleNamespace(**{**vars(msg), "data": msg.data[:-10]})
    with pytest.raises(InputError, match="too few for 2 x 2 points"):
        decode_pointcloud2(short, where="x.bag: topic /livox/lidar")
    with pytest.raises(InputError, match="do not fit point_step 20"):
        decode_pointcloud2(SimpleNamespace(**{**vars(msg), "point_step": 20}))
    nox = SimpleNamespace(**{**vars(msg), "fields": msg.fields[1:]})
    with pytest.raises(InputError, match="no x field"):
        decode_pointcloud2(nox)


def test_pointcloud2_packed_rgb_and_absolute_timestamp():
    import struct

    data = struct.pack("<fffIfd", 1.0, 2.0, 3.0, 0x00FF8001, 0.0, 10.25) + struct.pack("<fffIfd", 0, 0, 0, 0x00123456, 0.0, 10.0)
    msg = SimpleNamespace(
        header=_header(10, 0), height=1, width=2, is_bigendian=False, point_step=28, row_step=56,
        fields=[_field("x", 0, 7), _field("y", 4, 7), _field("z", 8, 7), _field("rgb", 12, 7), _field("timestamp", 20, 8)],
        data=np.frombuffer(data, np.uint8))
    f = decode_pointcloud2(msg)
    assert f.rgb_u8.tolist() == [[255, 128, 1], [0x12, 0x34, 0x56]]
    assert f.dt_s.tolist() == [0.25, 0.0]  # absolute stamps made relative to the header's
    big = struct.pack(">fffIfd", 1.0, 2.0, 3.0, 0x00FF8001, 0.0, 10.25) + struct.pack(">fffIfd", 0, 0, 0, 0x00123456, 0.0, 10.0)
    g = decode_pointcloud2(SimpleNamespace(**{**vars(msg), "is_bigendian": True, "data": np.frombuffer(big, np.uint8)}))
    np.testing.assert_array_equal(g.xyz, f.xyz)
    assert g.rgb_u8.tolist() == f.rgb_u8.tolist() and g.dt_s.tolist() == f.dt_s.tolist()
    ns = struct.pack("<fffIfd", 1.0, 2.0, 3.0, 0, 0.0, 10.25e9) * 2  # nanoseconds in a float field
    with pytest.raises(InputError, match="per-point time field 'timestamp' is up to 1.03e\\+10 s from the header"):
        decode_pointcloud2(SimpleNamespace(**{**vars(msg), "data": np.frombuffer(ns, np.uint8)}))


# ------------------------------------------------------------------------------ robustness


def _small_log(tmp_path, kind="ros1", edit=None, name="run"):
    run = make_run(duration_s=1.0, n_stereo=50, n_lidar=50, with_truth=False)
    m = messages(kind)
    msgs = bag_messages(run, m)
    if edit:
        msgs = edit(m, msgs)
    return write_messages(m, msgs, tmp_path / name, kind)


def test_truncated_and_corrupt_bags_name_the_file(tmp_path):
    folder = _small_log(tmp_path)
    (bag,) = folder.glob("*.bag")
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"run_0.bag: not a readable ROS bag"):
        open_run(bag)
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    with pytest.raises(InputError, match=r"run_0.bag: not a readable ROS bag"):
        open_run(folder)
    # A damaged message inside an intact split run: the error names the bag file and the topic.
    folder = write_bag(make_run(duration_s=1.0, n_stereo=50, n_lidar=50, with_truth=False), tmp_path / "split", split=2)
    bag = folder / "synth_1.bag"
    data = bytearray(bag.read_bytes())
    at = data.rfind(b"\x0a\x00\x00\x00velodyne_1")  # a cloud's frame_id, length-prefixed
    data[at:at + 4] = b"\xff\xff\xff\x00"
    bag.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"split/synth_1.bag: topic /velodyne_1/velodyne_points message \d+ "
                                         r"\(sensor_msgs/msg/PointCloud2\) does not decode"):
        open_run(folder)
    (tmp_path / "x.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)
    with pytest.raises(InputError, match=r"x.mcap: not a readable ROS bag"):
        open_run(tmp_path / "x.mcap")


def test_missing_topics_are_named_with_the_topics_present(tmp_path):
    path = _small_log(tmp_path, "sqlite3")
    with pytest.raises(InputError, match=r"missing odometry topic '/odom' \(required\); topics present: /deep_cloud, "
                                         r"/integrated_to_init, /multisense/imu/imu_data, /shock_pos, /tf_static"):
        open_run(path, odometry="/odom")
    with pytest.raises(InputError, match=r"none of the cloud topics /a, /b is in the log; topics present: /deep_cloud"):
        open_run(path, stereo="/a", velodyne_0="/b", velodyne_1="", livox="")
    got = open_run(path, stereo="")
    assert [s.name for s in got.streams] == ["velodyne_0"]
    with pytest.raises(InputError, match="unknown key rosbag.stero"):
        open_run(path, stero="/deep_cloud")


def test_repeated_stamps_dropped_backwards_ones_named(tmp_path):
    def repeat(m, msgs):  # re-publish the 3rd stereo cloud (same header) and an odometry message
        clouds = [x for x in msgs if x[0] == "/deep_cloud"]
        odom = [x for x in msgs if x[0] == "/integrated_to_init"]
        extra = [(c[0], c[1], c[2] + 0.001, c[3]) for c in (clouds[2], odom[4])]
        return sorted(msgs + extra, key=lambda x: x[2])

    got = open_run(_small_log(tmp_path, edit=repeat, name="a"))
    assert got.meta["dropped_repeated_frames"] == {"stereo": 1, "velodyne_0": 0} and got.meta["duplicate_poses"] == 1
    assert len(got.streams[0]) == 10

    def backwards(m, msgs):  # the 5th stereo cloud stamped before the 4th
        out, k = [], 0
        for x in msgs:
            if x[0] == "/deep_cloud":
                if k == 4:
                    c = x[3]
                    cloud = m.cloud(0.2, c.header.frame_id, np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8), None)
                    x = (x[0], x[1], x[2], cloud)
                k += 1
            out.append(x)
        return out

    with pytest.raises(InputError, match=r"b/run_0.bag: topic /deep_cloud header stamps: timestamp 4 \(0.2 s\) goes backwards"):
        open_run(_small_log(tmp_path, edit=backwards, name="b"))

    def empty(m, msgs):  # an empty stereo cloud is just a frame with no points
        return [(x[0], x[1], x[2], m.cloud(x[3].header.stamp.nanosec * 1e-9, x[3].header.frame_id,
                                            np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), None))
                if x[0] == "/deep_cloud" else x for x in msgs]

    got = open_run(_small_log(tmp_path, "mcap", edit=empty, name="c"))
    assert len(got.streams[0].frame(3)) == 0 and got.streams[0].frame(3).rgb_u8.shape == (0, 3)


def test_cloud_in_the_vehicle_frame_needs_no_transform(tmp_path):
    def vehicle_frame(m, msgs):  # no /tf_static; the LiDAR publishes in the odometry's child frame
        for x in msgs:
            if x[0] == "/velodyne_1/velodyne_points":
                x[3].header.frame_id = "/base_link"  # ROS1's optional leading slash
        return [x for x in msgs if x[0] not in ("/tf_static", "/deep_cloud")]

    got = open_run(_small_log(tmp_path, edit=vehicle_frame))
    assert [s.name for s in got.streams] == ["velodyne_0"] and got.imu is None
    np.testing.assert_array_equal(got.streams[0].T_vehicle_sensor, np.eye(4))


def test_missing_rosbags_names_the_extra(tmp_path, monkeypatch):
    import sys

    path = _small_log(tmp_path)
    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'dbff\[ros\]'"):
        open_run(path)


def test_preset_holds_the_defaults():
    from dbff.config import from_dict, load_yaml

    assert from_dict(RosbagConfig, load_yaml("rosbag")["rosbag"], "rosbag") == RosbagConfig()
