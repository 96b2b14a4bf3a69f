"""dbff: dense 2 cm bird's-eye-view maps for off-road robots with Deep Bayesian Future Fusion.

The flow: a source yields a :class:`~dbff.sources.base.Run`; :mod:`dbff.fusion` turns it into
(input, label) BEV pairs with :class:`~dbff.mapping.LocalMapper`; :mod:`dbff.store` writes them to
zarr; :mod:`dbff.data` reads them back for training.
"""

__version__ = "0.1.0"
