"""The dataset on disk and in torch: the zarr store, the torch Dataset, the model-facing tensor convention."""
