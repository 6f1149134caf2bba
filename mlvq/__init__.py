"""mlvq: evaluate MLVQ-compressed BTFs (Havran et al. 2010) on OpenCL devices.

The layout is the map: `mlvq.kernels` holds the decode (OpenCL kernel and NumPy reference),
`mlvq.service` the HTTP/gRPC server, `mlvq.clients` what render nodes use, `mlvq.encoder` the
path from BTF images to `.mlvq` files, and `mlvq.bench` the benchmarks.
"""

from mlvq.errors import DeviceUnavailable, InvalidInput, MLVQError, MLVQFormatError
from mlvq.materialset import Grid, Material, MaterialSet

__version__ = "0.1.0"

__all__ = ["DeviceUnavailable", "Grid", "InvalidInput", "MLVQError", "MLVQFormatError", "Material",
           "MaterialSet", "__version__"]
