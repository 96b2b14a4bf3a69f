"""dbff: dense 2 cm bird's-eye-view maps for off-road robots with Deep Bayesian Future Fusion.

The flow: a source yields a :class:`~dbff.sources.base.Run`; :mod:`dbff.fusion.pairs` turns it into
(input, label) BEV pairs with :class:`~dbff.fusion.mapping.LocalMapper`; :mod:`dbff.dataset.store` writes them to
zarr; :mod:`dbff.dataset.torch_dataset` reads them back for training.
"""

__version__ = "0.1.0"
