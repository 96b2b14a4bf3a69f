"""Distributed generation with Ray: THE BAR (serial and Ray generation of 3 simulated runs give
byte-identical stores, every array and complete flag compared), a failed run reported while the
others complete, resume after a partial Ray run, and store paths given as URLs.

The Ray tests share one local Ray session (2 CPUs) for the module: starting Ray costs 10-20 s here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from _formats import write_folder
from _synthetic import SMALL_GRID, make_run
from conftest import run_dbff
from dbff.dataset.location import store_path
from dbff.dataset.store import DatasetStore, StoreConfig
from dbff.fusion.generate import generate
from dbff.fusion.mapping import MapperConfig
from dbff.sections import FusionConfig
from dbff.sources import open_run

torch.set_num_threads(2)

FUSION = FusionConfig(sample_every_frames=5, past_s=1.0, future_m=8.0)
MAPPER = MapperConfig()
STORE = StoreConfig(rows_per_chunk=64)
N_RUNS = 3
PRESET = """\
grid: {length_m: 8.0, width_m: 8.0, res_m: 0.04, proximal_m: 2.0}
fusion: {sample_every_frames: 5, past_s: 1.0, future_m: 8.0}
store: {rows_per_chunk: 64}
"""


def _synthetic(k: int, duration_s: float = 7.5):
    """Run ``k`` of the three: different seeds, straight or curved, so a slot mix-up shows."""
    return make_run(name=f"run{k}", duration_s=duration_s, seed=k, curve_radius=(None, 12.0, -9.0)[k],
                    n_stereo=300, n_lidar=300)


def _arrays(path: Path | str) -> dict[str, bytes]:
    """Every array of the store as raw bytes (complete flags included), by path."""
    store = DatasetStore.open(path)
    names = store.array_names()
    assert "complete" in names and any(n.startswith("meta/") for n in names)
    return {name: np.ascontiguousarray(store.group[name][:]).tobytes() for name in names}


def _attrs(path: Path | str) -> dict:
    """The store's attributes without its identity (``store_uid``: every store gets its own, so
    predict and train --resume can tell a store rebuilt in place from the one they read)."""
    attrs = dict(DatasetStore.open(path).attrs)
    assert len(attrs.pop("store_uid")) == 32
    return attrs


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory) -> list[Path]:
    """The three runs written as plain folders (the workers open them from disk). One LiDAR cloud
    of run1, inside every sample's window, gets 5 NaN points: each task that maps it counts them,
    the summary must count them once."""
    root = tmp_path_factory.mktemp("runs")
    dirs = []
    for k in range(N_RUNS):
        write_folder(_synthetic(k), root / f"run{k}", "npy")
        dirs.append(root / f"run{k}")
    cloud = dirs[1] / "clouds" / "lidar" / "000030.npy"
    xyz = np.load(cloud)
    xyz[:5] = np.nan
    np.save(cloud, xyz)
    return dirs


@pytest.fixture(scope="module")
def serial_store(tmp_path_factory, run_dirs) -> tuple[Path, object]:
    """The reference: the serial path over the same three runs."""
    path = tmp_path_factory.mktemp("serial") / "serial.zarr"
    summary = generate([open_run(d) for d in run_dirs], path, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    return path, summary


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray session for the module (generate_distributed uses it as it is)."""
    ray = pytest.importorskip("ray")
    # The in-memory runs' frame loaders are closures from tests/_synthetic.py: workers need it.
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING",
             runtime_env={"env_vars": {"PYTHONPATH": str(Path(__file__).resolve().parent)}})
    yield ray
    ray.shutdown()


# ------------------------------------------------------------------------------------ quick tests


def test_store_path_forms():
    assert store_path("data/x.zarr") == Path("data/x.zarr")
    assert store_path(Path("/a/b.zarr")) == Path("/a/b.zarr")
    assert store_path("file:///tmp/some%20dir/x.zarr/") == Path("/tmp/some dir/x.zarr")
    assert store_path("file://localhost/tmp/x.zarr") == Path("/tmp/x.zarr")
    assert store_path("s3://bucket/prefix/x.zarr/") == "s3://bucket/prefix/x.zarr"
    with pytest.raises(Exception, match="local path"):
        store_path("file://otherhost/tmp/x.zarr")


def test_serial_generation_through_an_fsspec_url_matches_a_local_store(tmp_path):
    """memory:// goes through fsspec (zarr's FsspecStore and the store's remote file operations:
    create, resume, refuse, overwrite), as s3:// would; file:// is the local folder."""
    fsspec = pytest.importorskip("fsspec")
    run = _synthetic(0, duration_s=6.0)  # 3 samples
    local = tmp_path / "local.zarr"
    generate(run, local, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    store = DatasetStore.open(local)
    # Separate writers never share a chunk: every array, metadata and flags included, has one
    # sample per chunk along the sample axis.
    assert all(store.group[name].chunks[0] == 1 for name in store.array_names())
    url = "memory://dbff-test/url.zarr"
    first = generate(run, url, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    assert _arrays(url) == _arrays(local)
    with fsspec.open(f"{url}/config.yaml", "rt") as fh:
        assert "fusion:" in fh.read()
    again = generate(run, url, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)  # resume: nothing to do
    assert again.written == 0 and again.skipped_existing == first.written
    with pytest.raises(Exception, match="different"):
        generate(run, url, SMALL_GRID, MAPPER, FusionConfig(sample_every_frames=4, past_s=1.0, future_m=8.0),
                 STORE, progress=False)
    generate(run, url, SMALL_GRID, MAPPER, FUSION, STORE, progress=False, overwrite=True)
    assert _arrays(url) == _arrays(local)
    file_url = (tmp_path / "file.zarr").as_uri()
    generate(run, file_url, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    assert (tmp_path / "file.zarr" / "zarr.json").is_file() and _arrays(file_url) == _arrays(local)


def test_missing_ray_gives_the_install_hint(monkeypatch):
    import builtins

    from dbff.errors import MissingDependencyError
    from dbff.fusion.distributed import ray_session as session

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    monkeypatch.delitem(__import__("sys").modules, "ray", raising=False)
    with pytest.raises(MissingDependencyError, match=r"pip install 'dbff\[ray\]'"):
        with session(2):
            pass


# -------------------------------------------------------------------------------------- Ray tests


@pytest.mark.slow
def test_ray_store_is_byte_identical_to_the_serial_one(ray_session, serial_store, run_dirs, tmp_path):
    """THE BAR: 3 runs, 2 workers, tasks of 2 samples (so tasks of one run finish in any order
    and start with a cold frame cache): every array, the complete flags and the attributes equal."""
    from dbff.fusion.distributed import generate_distributed

    ref, ref_summary = serial_store
    out = tmp_path / "ray.zarr"
    summary = generate_distributed(run_dirs, out, SMALL_GRID, MAPPER, FUSION, STORE, progress=False,
                                   workers=2, samples_per_task=2)
    assert summary.failures == [] and summary.samples_missing == 0
    assert summary.tasks > N_RUNS and summary.runs == [f"run{k}" for k in range(N_RUNS)]
    assert summary.run_paths == [str(d) for d in run_dirs]
    for key in ("planned", "written", "skipped_no_past", "skipped_no_future", "frames_skipped",
                "points_nonfinite", "points_mapped"):
        assert getattr(summary, key) == getattr(ref_summary, key), key
    assert summary.points_nonfinite == 5
    arrays = _arrays(out)
    assert arrays == _arrays(ref)
    assert np.frombuffer(arrays["complete"], bool).all()
    meta = DatasetStore.open(out).read_meta()
    assert sorted(set(meta["run_index"].tolist())) == [0, 1, 2]
    assert _attrs(out) == _attrs(ref)
    assert DatasetStore.open(out).attrs["store_uid"] != DatasetStore.open(ref).attrs["store_uid"]
    assert not list(out.rglob("*.partial"))


@pytest.mark.slow
def test_in_memory_runs_with_truth_and_a_file_url(ray_session, tmp_path):
    """Run objects are shipped to the workers; truth layers are written too; the store is a
    file:// URL."""
    from dbff.fusion.distributed import generate_distributed

    runs = [_synthetic(k) for k in range(N_RUNS)]
    ref = tmp_path / "serial.zarr"
    generate(runs, ref, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    url = (tmp_path / "ray.zarr").as_uri()
    summary = generate_distributed(runs, url, SMALL_GRID, MAPPER, FUSION, STORE, progress=False, workers=2)
    assert summary.failures == [] and summary.run_paths == [None] * N_RUNS
    arrays = _arrays(url)
    assert any(k.startswith("truth/") for k in arrays)
    assert arrays == _arrays(ref)


@pytest.mark.slow
def test_failed_runs_are_reported_the_rest_complete_and_a_rerun_resumes(ray_session, run_dirs, serial_store, tmp_path):
    """A corrupt run folder (unreadable poses) and a run with a truncated cloud file among good
    runs: both reported, every other sample written; after the cloud is repaired, the same call
    writes only the missing samples and the store equals the serial one."""
    import shutil

    from dbff.fusion.distributed import generate_distributed

    corrupt = tmp_path / "corrupt"
    shutil.copytree(run_dirs[0], corrupt)
    (corrupt / "poses.txt").write_text("this is not a poses file\n")
    damaged = tmp_path / "run2"  # the same run name as run_dirs[2]: the store must match the serial one
    shutil.copytree(run_dirs[2], damaged)
    cloud = sorted((damaged / "clouds" / "lidar").glob("*.npy"))[55]
    good_bytes = cloud.read_bytes()
    cloud.write_bytes(good_bytes[: len(good_bytes) // 2])
    runs = [run_dirs[0], corrupt, run_dirs[1], damaged]
    out = tmp_path / "ray.zarr"

    first = generate_distributed(runs, out, SMALL_GRID, MAPPER, FUSION, STORE, progress=False,
                                 workers=2, samples_per_task=3)
    by_stage = {f.stage: f for f in first.failures}
    assert sorted(by_stage) == ["generate", "open"] and first.runs_failed == 2
    assert by_stage["open"].run == str(corrupt) and "poses.txt" in by_stage["open"].error
    failed = by_stage["generate"]
    assert failed.run == "run2" and cloud.name in failed.error and failed.sample.startswith("run2:")
    assert failed.samples_missing == first.samples_missing > 0 and "Traceback" in failed.traceback
    assert first.runs == ["run0", "run1", "run2"]
    ref, _ = serial_store
    ref_runs = DatasetStore.open(ref).read_meta()["run_index"]  # the same slots as this store's
    store = DatasetStore.open(out)
    done = store.complete_mask()
    assert store.n == len(ref_runs) and (~done).sum() == first.samples_missing
    assert done[ref_runs < 2].all() and done[ref_runs == 2].any() and not done[ref_runs == 2].all()
    assert (store.read_meta()["run_index"][done] == ref_runs[done]).all()

    cloud.write_bytes(good_bytes)
    # A killed writer's temporary chunk file: the driver removes it before any worker starts.
    leftover = out / "label" / "height_mm" / "c.0.0.0.0123456789abcdef.partial"
    leftover.write_bytes(b"torn")
    second = generate_distributed(runs, out, SMALL_GRID, MAPPER, FUSION, STORE, progress=False, workers=2)
    assert [f.stage for f in second.failures] == ["open"]
    assert second.written == first.samples_missing and second.skipped_existing == first.written
    assert second.samples_missing == 0 and not leftover.exists()
    assert _arrays(out) == _arrays(ref)


@pytest.mark.slow
def test_cli_generate_with_workers(run_dirs, serial_store, tmp_path):
    """`dbff generate --workers 2` (its own local Ray cluster): same store as the serial path; a
    corrupt run among them is reported and the exit code says the call was incomplete."""
    pytest.importorskip("ray")
    preset = tmp_path / "preset.yaml"
    preset.write_text(PRESET)
    out = tmp_path / "cli.zarr"
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    res = run_dbff("generate", *run_dirs, corrupt, "--preset", preset, "--out", out, "--workers", "2")
    assert res.returncode == 1, res.stderr
    assert str(corrupt) in res.stderr and "open failed" in res.stderr
    ref, _ = serial_store
    assert _arrays(out) == _arrays(ref)
    paths = json.loads((out / "zarr.json").read_text())["attributes"]["run_paths"]
    assert paths == [str(d.resolve()) for d in run_dirs]
