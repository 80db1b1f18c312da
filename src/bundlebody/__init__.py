"""bundlebody: whole-video bundle adjustment of a parametric body model.

The public API is the short explicit list below; everything else is internal.
"""

from bundlebody._version import __version__
from bundlebody.errors import BundleBodyError

__all__ = ["__version__", "BundleBodyError"]
