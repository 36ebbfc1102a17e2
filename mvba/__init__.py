"""mvba: incremental bundle adjustment for multi-camera fisheye rigs with points at infinity.

The library never prints and never imports `cli/`; it logs to the ``mvba`` logger, which has a
NullHandler so that an application decides where messages go.
"""
import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

from mvba.errors import MvbaError  # noqa: E402  (re-exported: the one exception users catch)

__all__ = ["MvbaError", "__version__"]
