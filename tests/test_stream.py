"""``dbff stream``: the rolling buffer maps what ``dbff generate`` stored, every tick is written,
and the ROS 2 bag reads back with rosbags as the arrays that were written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_dbff
from dbff.errors import InputError


def test_streamed_maps_equal_the_stored_input_maps(tiny_run, tiny_store, tiny_preset):
    """Frames taken in one by one, in time order, and dropped after past_s give, at each stored
    sample's time, exactly the input map `dbff generate` wrote for it."""
    from dbff.dataset.store import DatasetStore
    from dbff.fusion.mapping import LocalMapper
    from dbff.fusion.pairs import footprint_bbox
    from dbff.geometry import EgoFrame
    from dbff.inference.stream import FrameBuffer
    from dbff.settings import load_settings
    from dbff.sources import open_run

    cfg = load_settings(str(tiny_preset), [])
    run = open_run(tiny_run)
    store = DatasetStore.open(tiny_store)
    meta = store.read_meta()
    order = np.argsort(meta["time"])
    buffer = FrameBuffer(run, np.round(run.poses.xyz[0]), cfg.fusion.past_s)
    mapper = LocalMapper(store.grid, cfg.mapper)
    assert len(order) >= 3
    for slot in order:
        t = float(meta["time"][slot])
        buffer.advance(t)
        ego = run.poses.ego_frame(t)
        local = EgoFrame(ego.xyz - buffer.origin, ego.yaw)
        got = mapper(buffer.cloud(footprint_bbox(store.grid, local)), local).arrays()
        want = store.read_layers("input", int(slot))
        for name, arr in want.items():
            if name == "height_m":  # the store keeps it to the nearest millimetre (format 2)
                np.testing.assert_allclose(got[name], arr, rtol=0, atol=0.0005 + 1e-6, err_msg=f"slot {slot} {name}")
            else:
                np.testing.assert_array_equal(got[name], arr, err_msg=f"slot {slot} {name}")
    # The buffer holds no frame older than past_s.
    assert min(f.t_min for _, _, f in buffer.frames) >= float(meta["time"][order[-1]]) - cfg.fusion.past_s


def test_tick_times_and_options():
    from types import SimpleNamespace

    from dbff.inference.stream import StreamOptions, tick_times

    run = SimpleNamespace(name="r", poses=SimpleNamespace(t=np.array([10.0, 11.0, 13.1])))
    assert tick_times(run, StreamOptions(rate_hz=2.0)) == pytest.approx([10.5, 11.0, 11.5, 12.0, 12.5, 13.0])
    assert tick_times(run, StreamOptions(rate_hz=1.0, start_s=1.0, duration_s=1.0)) == pytest.approx([12.0, 13.0])
    with pytest.raises(InputError, match="leave no tick"):
        tick_times(run, StreamOptions(start_s=5.0))
    with pytest.raises(InputError, match="--rate must be a positive"):
        StreamOptions(rate_hz=0.0)


def test_stream_command_writes_every_tick_and_a_bag_rosbags_reads(tiny_run, tiny_ckpt, tiny_preset, tmp_path):
    pytest.importorskip("rosbags", reason="the ros extra is not installed")
    import zarr
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    out = tmp_path / "stream"
    res = run_dbff("stream", tiny_run, "--ckpt", tiny_ckpt, "--out", out, "--rate", 4, "--bag", "--preset", tiny_preset)
    assert res.returncode == 0, res.stderr
    assert "Hz delivered" in res.stderr and "back to back" in res.stderr and "p95" in res.stderr
    seq = zarr.open_group(str(out / "stream.zarr"), mode="r")
    stamps = seq["stamp_s"][:]
    n = len(stamps)
    assert n >= 20 and seq.attrs["ticks_written"] == n and np.all(np.diff(stamps) == pytest.approx(0.25))
    ticks = [json.loads(line) for line in (out / "ticks.jsonl").read_text().splitlines()]
    assert [t["tick"] for t in ticks] == list(range(n)) and [t["stamp_s"] for t in ticks] == pytest.approx(stamps)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ticks"] == n and set(summary["latency_s"]) == {"map", "complete", "write", "total"}
    assert (out / "config.yaml").is_file() and (out / "settings.yaml").is_file()
    assert not list(out.glob(".*partial*"))

    ts = get_typestore(Stores.ROS2_HUMBLE)
    seen: dict[str, list] = {}
    with Reader(out / "stream_bag") as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == {"/dbff/rgb": "sensor_msgs/msg/Image", "/dbff/height": "sensor_msgs/msg/Image",
                         "/dbff/odom": "nav_msgs/msg/Odometry"}
        for conn, stamp_ns, raw in reader.messages():
            seen.setdefault(conn.topic, []).append((stamp_ns, ts.deserialize_cdr(raw, conn.msgtype)))
    rgb, height = seq["rgb_u8"][:], seq["height_m"][:]
    pose = seq["pose"][:]
    for topic, msgs in seen.items():
        assert len(msgs) == n, topic
        ns = np.array([s for s, _ in msgs])
        assert np.all(np.diff(ns) > 0), topic
        assert ns == pytest.approx(stamps * 1e9, abs=1)
        for k, (s, m) in enumerate(msgs):
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == s
            if topic == "/dbff/odom":
                assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_link")
                p, q = m.pose.pose.position, m.pose.pose.orientation
                assert [p.x, p.y, p.z, q.x, q.y, q.z, q.w] == pytest.approx(pose[k])
                continue
            assert m.header.frame_id == "dbff_bev" and (m.height, m.width) == height.shape[1:]
            if topic == "/dbff/rgb":
                assert m.encoding == "rgb8" and m.step == 3 * m.width
                np.testing.assert_array_equal(m.data.reshape(m.height, m.width, 3), np.moveaxis(rgb[k], 0, -1))
            else:
                assert m.encoding == "32FC1" and m.step == 4 * m.width and not m.is_bigendian
                np.testing.assert_array_equal(m.data.view("<f4").reshape(m.height, m.width), height[k])


def test_stream_bag_without_rosbags_says_how_to_install(monkeypatch):
    import builtins

    from dbff.inference.sequence import require_rosbags

    real_import = builtins.__import__

    def no_rosbags(name, *a, **k):
        if name.startswith("rosbags"):
            raise ImportError(f"No module named {name!r}", name=name)
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_rosbags)
    with pytest.raises(InputError, match=r"pip install 'dbff\[ros\]'"):
        require_rosbags()


FREED_BUFFER = """
import sys
import numpy as np
from dbff.inference.stream import memory_mb, pin_mmap_threshold
if sys.argv[1] == "pin":
    assert pin_mmap_threshold() == 1 << 20
a = np.ones(16 << 20, np.uint8); del a  # a freed 16 MiB mapping: glibc's adaptive threshold rises to it
base = memory_mb()[0]
b = np.ones(8 << 20, np.uint8)
c = np.ones(64 << 10, np.uint8)  # allocated after b, so b's memory is not at the heap's top
del b
print(memory_mb()[0] - base)
"""


def test_a_pinned_mmap_threshold_returns_a_freed_tick_buffer():
    """The resident memory an 8 MiB buffer leaves behind once freed, read from /proc: glibc's
    adaptive default keeps it (after a larger buffer came and went), the pinned threshold does not."""
    import platform
    import subprocess
    import sys

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc's allocator only")
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("MALLOC_")}
    left = {}
    for mode in ("default", "pin"):
        res = subprocess.run([sys.executable, "-c", FREED_BUFFER, mode], capture_output=True, text=True, env=env, check=True)
        left[mode] = float(res.stdout.split()[-1])
    assert left["default"] > 6.0 and abs(left["pin"]) < 1.0, left


def test_summary_memory_growth_anonymous_and_all_resident_by_hand():
    from dbff.inference.stream import TickLog, summarise

    def tick(i, anon, file_mb):
        return TickLog(tick=i, stamp_s=0.5 * i, n_points=1, map_s=0.1, complete_s=0.2, write_s=0.1, total_s=0.4,
                       rss_anon_mb=anon, rss_file_mb=file_mb, buffer_mb=1.0)

    # 20 ticks: tenths of 2. Anonymous memory flat at 100 MB; file-backed 100 MB -> 300 MB.
    logs = [tick(i, 100.0, 100.0 if i < 2 else 300.0) for i in range(20)]
    s = summarise(logs, rate_hz=2.0, seconds=10.0, outputs={})
    assert s.rss_growth == pytest.approx(0.0) and s.rss_total_growth == pytest.approx(400.0 / 200.0 - 1.0)
    assert s.rate_drop == pytest.approx(0.0) and s.achieved_hz == pytest.approx(2.5)
    # 20 ticks over 10 s of wall time (a realtime replay at 2 Hz): 2 Hz delivered, 2.5 Hz back to back.
    assert s.delivered_hz == pytest.approx(2.0)
