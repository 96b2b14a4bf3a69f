"""Stores and checkpoints written before the stages moved into subpackages still load, and read and
predict what the old code did: ``tests/fixtures/flat_layout`` holds a labelled store and two
checkpoints written by the flat layout, and ``expected.npz`` what that code read from them and
predicted (``record.py`` there says how)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures" / "flat_layout"


@pytest.fixture(scope="module")
def expected() -> dict[str, np.ndarray]:
    with np.load(FIXTURES / "expected.npz") as d:
        return {k: d[k] for k in d.files}


@pytest.fixture()
def old_store(tmp_path) -> Path:
    """A copy, so a test that repairs or labels cannot change the fixture."""
    return Path(shutil.copytree(FIXTURES / "store.zarr", tmp_path / "store.zarr"))


def test_an_old_store_reads_what_it_held(old_store, expected):
    from dbff.dataset.store import DatasetStore
    from dbff.downstream.costs import labelled_slots, read_costs
    from dbff.layers import MAP_LAYERS, TRUTH_LAYERS

    store = DatasetStore.open(old_store)
    np.testing.assert_array_equal(store.complete_indices(), expected["complete"])
    np.testing.assert_array_equal(labelled_slots(store), expected["labelled"])
    meta = store.read_meta()
    for key in [k for k in expected if k.startswith("meta/")]:
        np.testing.assert_array_equal(meta[key.split("/", 1)[1]], expected[key], err_msg=key)
    checked = 0
    for slot in expected["complete"]:
        for section, layers in (("input", MAP_LAYERS), ("label", MAP_LAYERS), ("truth", TRUTH_LAYERS)):
            got = store.read_layers(section, int(slot))
            assert set(got) == {la.name for la in layers}
            for la in layers:  # the old code keyed them by their stored names
                old = f"{section}/{la.stored_as}/{slot}"
                np.testing.assert_array_equal(got[la.name], expected[old], err_msg=old)
                assert got[la.name].dtype == expected[old].dtype
                checked += 1
        costs = read_costs(store, int(slot))
        np.testing.assert_array_equal(costs.cost, expected[f"costs/cost/{slot}"])
        np.testing.assert_array_equal(costs.speed_mps, expected[f"costs/speed/{slot}"])
    n_recorded = sum(k.split("/")[0] in ("input", "label", "truth") for k in expected)
    assert checked == n_recorded > 0


@pytest.mark.parametrize("name", ["unet", "bayes-unet-e2"])
def test_an_old_checkpoint_predicts_what_it_did(old_store, expected, name):
    from dbff.dataset.torch_dataset import BevPairDataset
    from dbff.inference.predict import Completer

    completer = Completer.from_checkpoint(FIXTURES / "ck" / name / "last.ckpt", precision="32")
    assert completer.grid == {"length_m": 4.0, "width_m": 2.0, "res_m": 0.1, "proximal_m": 0.8}
    got = completer(BevPairDataset(old_store, crop=None)[0].input).numpy()
    # Another CPU may round a few colours the other way and differ in the last float bits.
    rgb_diff = np.abs(got["rgb_u8"].astype(int) - expected[f"pred/{name}/rgb_u8"])
    assert rgb_diff.max() <= 1 and (rgb_diff > 0).mean() < 0.01
    np.testing.assert_allclose(got["height_m"], expected[f"pred/{name}/height_m"], atol=1e-4)
