"""smdnets: Stereo Mixture Density Networks (Tosi et al., CVPR 2021), as a tested library.

The package is organised one concept per module: :mod:`smdnets.mixture` (the bimodal Laplacian),
:mod:`smdnets.head` (the SMD head), :mod:`smdnets.query` (continuous coordinates),
:mod:`smdnets.losses`, :mod:`smdnets.sampling`, :mod:`smdnets.metrics`,
:mod:`smdnets.postprocess`, :mod:`smdnets.backbones`, :mod:`smdnets.model`, :mod:`smdnets.data`.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
