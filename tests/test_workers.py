"""Worker processes (dbff.workers): a dead worker is a one-line error within seconds, never a
wait; leaving early or losing the parent ends every worker; results come back in order."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from dbff.errors import WorkerDied
from dbff.workers import WorkerPool, map_ordered, start_method


def _square(x: int) -> int:
    return x * x


def _slow_square(x: int) -> int:
    time.sleep(0.05 * (x % 3))  # out-of-order finishing
    return x * x


def _die_at_3(x: int) -> int:
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.2)
    return x


def _raise_at_2(x: int) -> int:
    if x == 2:
        raise KeyError(f"no item {x}")
    return x


def _sleep(x: float) -> float:
    time.sleep(x)
    return x


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it has ended all the same.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_gone(pids, timeout: float) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if not any(_alive(p) for p in pids):
            return True
        time.sleep(0.05)
    return False


def test_never_forks_the_caller():
    assert start_method() in ("forkserver", "spawn")


def test_results_come_back_in_order_with_a_bounded_window():
    items = list(range(23))
    assert list(map_ordered(_slow_square, items, workers=2, what="test", window=3)) == [x * x for x in items]
    assert list(map_ordered(_square, [], workers=2, what="test")) == []


def test_a_killed_worker_is_an_error_naming_the_signal_within_seconds():
    t0 = time.perf_counter()
    with pytest.raises(WorkerDied) as info:
        list(map_ordered(_die_at_3, range(10), workers=2, what="simulate"))
    assert time.perf_counter() - t0 < 20
    msg = str(info.value)
    assert msg.startswith("simulate: worker ") and "killed by SIGKILL" in msg and "out-of-memory" in msg, msg
    assert "rerun the same command" in msg and "\n" not in msg


def test_an_error_in_a_task_reaches_the_caller_as_itself():
    with pytest.raises(KeyError, match="no item 2"):
        list(map_ordered(_raise_at_2, range(6), workers=2, what="test"))


def test_sigterm_ends_a_worker_whatever_handler_the_parent_installed():
    """Lightning and Ray install SIGTERM handlers in the caller; a worker must still end on SIGTERM
    (the multiprocessing.Pool hang: a worker ignored the SIGTERM of Pool.terminate)."""
    old = signal.signal(signal.SIGTERM, lambda *_: None)
    try:
        with WorkerPool(2, "test") as pool:
            fut = pool.submit(_sleep, 30.0)
            deadline = time.time() + 30
            while not pool.pids() and time.time() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)  # the worker is inside the task
            for pid in pool.pids():
                os.kill(pid, signal.SIGTERM)
            t0 = time.perf_counter()
            with pytest.raises(WorkerDied, match="killed by SIGTERM"):
                pool.result(fut)
            assert time.perf_counter() - t0 < 10
    finally:
        signal.signal(signal.SIGTERM, old)


def test_leaving_early_kills_the_workers_instead_of_waiting():
    t0 = time.perf_counter()
    pool = WorkerPool(2, "test")
    with pytest.raises(RuntimeError, match="stop"):
        with pool:
            it = pool.map_ordered(_sleep, [0.0, 60.0, 60.0, 60.0])
            assert next(it) == 0.0
            pids = pool.pids()
            raise RuntimeError("stop")
    assert time.perf_counter() - t0 < 20
    assert _wait_gone(pids, 5)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_workers_end_when_their_parent_is_killed(tmp_path):
    """SIGKILL of the command (nothing of it can clean up) leaves no worker behind."""
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from dbff.workers import WorkerPool
        from test_workers import _sleep
        if __name__ == "__main__":
            pool = WorkerPool(2, "test")
            futs = [pool.submit(_sleep, 120.0) for _ in range(2)]
            while len(pool.pids()) < 2:
                time.sleep(0.05)
            print(" ".join(map(str, pool.pids())), flush=True)
            time.sleep(120)
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        proc.kill()
        proc.wait(timeout=10)
        assert _wait_gone(pids, 10), [p for p in pids if _alive(p)]
    finally:
        proc.kill()


# ----------------------------------------------------------------------- dbff simulate


def _descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (read from /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().split(")")[-1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _workers_of(pid: int) -> list[int]:
    """The pool workers below ``pid``: the children of its fork server (or its spawned children)."""
    def cmd(p: int) -> str:
        try:
            return Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            return ""
    servers = [p for p in _descendants(pid) if "forkserver" in cmd(p)]
    if servers:
        return sorted(set().union(*(_descendants(s) for s in servers)))
    return sorted(p for p in _descendants(pid) if "multiprocessing" in cmd(p) and "resource_tracker" not in cmd(p))


def _names_the_death(line: str, what: str, pid: int | None = None) -> bool:
    """Whether ``line`` says which pool lost a worker and how: "killed by SIGKILL" for the killed
    one, or "exit code 255", which is what multiprocessing reports for a fork-server child whose
    status the fork server did not deliver (seen once in five suite runs on a loaded 2-core
    machine: every worker of the pool read 255; the command still ended with this one line)."""
    killed = f"worker {pid} killed by SIGKILL" if pid is not None else "killed by SIGKILL"
    return f"{what}: worker " in line and (killed in line or "exit code 255" in line)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_killed_simulate_worker_is_a_one_line_error_and_the_rerun_finishes(tmp_path, tiny_preset):
    from dbff.config import load_config
    from dbff.sources.sim import SimConfig, simulate

    out = tmp_path / "run"
    args = [sys.executable, "-m", "dbff", "simulate", "--preset", str(tiny_preset), "--out", str(out), "--length", "12"]
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err)
        deadline = time.time() + 120
        workers: list[int] = []
        while len(workers) < 2 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
            workers = _workers_of(proc.pid)
        assert len(workers) >= 2, err_path.read_text()
        time.sleep(2.0)
        os.kill(workers[0], signal.SIGKILL)
        t0 = time.perf_counter()
        proc.wait(timeout=60)
        assert time.perf_counter() - t0 < 60
    stderr = err_path.read_text()
    assert proc.returncode == 1, stderr[-2000:]
    assert "Traceback" not in stderr
    lines = [ln for ln in stderr.splitlines() if ln.startswith("dbff: error:")]
    assert len(lines) == 1 and _names_the_death(lines[0], "simulate", workers[0]), stderr[-2000:]
    assert not out.exists()
    assert _wait_gone(workers, 10)

    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    # The rerun equals an uninterrupted in-process run of the same config.
    cfg = load_config(SimConfig, tiny_preset, ["length_m=12"], section="sim")
    ref = simulate(cfg, tmp_path / "ref", progress=False, workers=1)
    for rel in ("poses.npy", "streams/stereo/points.npy", "streams/velodyne_0/points.npy", "streams/livox/points.npy"):
        np.testing.assert_array_equal(np.load(out / rel), np.load(ref / rel), err_msg=rel)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_killed_dataloader_worker_is_a_one_line_error_and_resume_finishes(tiny_store, tiny_train_preset, tmp_path):
    out = tmp_path / "t"
    args = [sys.executable, "-m", "dbff", "train", "--model", "unet", "--data", str(tiny_store), "--out", str(out),
            "--preset", str(tiny_train_preset), "--set", "train.max_steps=400", "--set", "train.num_workers=2",
            "--set", "train.ckpt_every_steps=2"]
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err)
        deadline = time.time() + 300
        while not (out / "last.ckpt").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
        workers = _workers_of(proc.pid)
        assert workers, err_path.read_text()[-2000:]
        os.kill(workers[0], signal.SIGKILL)
        t0 = time.perf_counter()
        proc.wait(timeout=60)
        assert time.perf_counter() - t0 < 60
    stderr = err_path.read_text()
    assert proc.returncode == 1, stderr[-2000:]
    assert "Traceback" not in stderr, stderr[-2000:]
    lines = [ln for ln in stderr.splitlines() if ln.startswith("dbff: error:")]
    assert len(lines) == 1 and "train: DataLoader worker" in lines[0] and "--resume" in lines[0], stderr[-2000:]
    res = subprocess.run([*args[:-4], "--set", "train.max_steps=6", "--resume"], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]


def test_a_hanging_test_fails_by_name_under_the_suites_timeout(tmp_path):
    """pyproject.toml's per-test limit is active: a test that never ends fails, named, and the
    run goes on (here with the limit lowered to 2 s)."""
    root = Path(__file__).resolve().parents[1]
    (tmp_path / "test_hang.py").write_text("import time\n\ndef test_forever():\n    time.sleep(600)\n\n"
                                           "def test_after():\n    assert True\n")
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "pytest", "-c", str(root / "pyproject.toml"), "--rootdir", str(tmp_path),
                          "-o", "timeout=2", "-p", "no:cacheprovider", "-q", str(tmp_path / "test_hang.py")],
                         capture_output=True, text=True, timeout=120)
    assert time.perf_counter() - t0 < 60
    assert res.returncode == 1, res.stdout[-2000:]
    assert "FAILED" in res.stdout and "test_forever" in res.stdout and "Timeout" in res.stdout, res.stdout[-2000:]
    assert "1 failed, 1 passed" in res.stdout


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_killed_demo_worker_is_a_one_line_error_and_the_rerun_finishes(tmp_path):
    from test_demo import TINY_DEMO

    preset = tmp_path / "tiny_demo.yaml"
    preset.write_text(TINY_DEMO)
    args = [sys.executable, "-m", "dbff", "demo", "--preset", str(preset), "--out", str(tmp_path / "demo")]
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err)
        deadline = time.time() + 120
        workers: list[int] = []
        while not workers and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
            workers = _workers_of(proc.pid)
        assert workers, err_path.read_text()[-2000:]
        time.sleep(1.0)
        os.kill(workers[0], signal.SIGKILL)
        proc.wait(timeout=60)
    stderr = err_path.read_text()
    assert proc.returncode == 1 and "Traceback" not in stderr, stderr[-2000:]
    lines = [ln for ln in stderr.splitlines() if ln.startswith("dbff: error:")]
    assert len(lines) == 1 and _names_the_death(lines[0], "demo: simulate"), stderr[-2000:]
    res = subprocess.run(args, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "demo" / "report" / "index.html").is_file()


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_killed_ray_generation_worker_is_retried_and_the_store_is_whole(tmp_path):
    """Ray starts its own workers; one killed in the middle of a task is retried (the task's
    ``max_retries``), so the command finishes with every sample, or says which run failed."""
    pytest.importorskip("ray")
    from _formats import write_folder
    from dbff.dataset.store import DatasetStore
    from test_distributed import PRESET, _synthetic

    runs = []
    for k in range(3):
        root = tmp_path / f"run{k}"
        write_folder(_synthetic(k, duration_s=15.0), root, "npy")
        runs.append(root)
    preset = tmp_path / "preset.yaml"
    preset.write_text(PRESET)
    out = tmp_path / "s.zarr"
    args = [sys.executable, "-m", "dbff", "generate", *map(str, runs), "--preset", str(preset), "--out", str(out),
            "--workers", "2"]
    err_path = tmp_path / "stderr.txt"
    killed = None
    with open(err_path, "w") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err)
        deadline = time.time() + 240
        while killed is None and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
            for d in Path("/proc").iterdir():
                if d.name.isdigit():
                    try:
                        cmd = (d / "cmdline").read_bytes()
                    except OSError:
                        continue
                    if cmd.startswith(b"ray::_generate_task"):
                        os.kill(int(d.name), signal.SIGKILL)
                        killed = int(d.name)
                        break
        proc.wait(timeout=300)
    stderr = err_path.read_text()
    if killed is None:
        pytest.fail(f"no Ray generation worker was seen to kill: {stderr[-1500:]}")
    assert "Traceback" not in stderr
    if proc.returncode == 0:  # retried: the store is whole
        assert DatasetStore.open(out).complete_mask().all()
    else:  # out of retries: one line naming the failed run, and the rerun completes it
        assert proc.returncode == 1 and "failed" in stderr
        res = subprocess.run(args, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        assert DatasetStore.open(out).complete_mask().all()


@pytest.mark.parametrize("exc", [ConnectionResetError(104, "Connection reset by peer"), EOFError()])
def test_a_dataloader_worker_killed_while_handing_over_a_batch_is_a_dead_worker(exc):
    """Killed while its batch's shared memory was on its way, a worker resets the connection
    before torch sees it gone (seen in a suite run of the kill test above: exit 2 and
    'Connection reset by peer' as if writing the output had failed). With DataLoader workers and
    one process it is a dead worker (exit 1, --resume); without workers the error passes on."""
    from types import SimpleNamespace

    from dbff.training.loop import _fit

    def fit(*args, **kwargs):
        raise exc

    trainer = SimpleNamespace(fit=fit, interrupted=False, world_size=1)
    with pytest.raises(WorkerDied, match=r"train: DataLoader worker connection lost while reading a batch .*--resume"):
        _fit(trainer, None, SimpleNamespace(cfg=SimpleNamespace(num_workers=2)), None)
    with pytest.raises(type(exc)):
        _fit(trainer, None, SimpleNamespace(cfg=SimpleNamespace(num_workers=0)), None)
