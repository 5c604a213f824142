"""GeGS: GeGS-PCR colored point-cloud registration (NeurIPS 2025), coarse to fine.

Public API (more lands with the pipeline issues):

- :func:`gegs.io.read_cloud`, :func:`gegs.io.write_ply`: colored clouds from common formats.
- :func:`gegs.data.pairs.load_pair`, :func:`gegs.data.pairs.save_pair`: the npz pair format.
- :mod:`gegs.data.synthetic`: procedural colored scan pairs with a requested overlap.
- :mod:`gegs.metrics`: RRE, RTE, RMSE, RR, IR, FMR, PIR.
"""

from gegs.errors import GegsError, InputError
from gegs.types import Pair, PointCloud

__version__ = "0.1.0"
__all__ = ["GegsError", "InputError", "Pair", "PointCloud", "__version__"]
